"""One trial = (suite, task, method, seed, budget): pretrain (cached) -> fine-tune -> evaluate on a
schedule -> records. Runs the same in-process (serial) or inside a Ray worker."""

from __future__ import annotations

import math
import os
import platform
import random
import time
import traceback
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

import bench
from bench.config import Budget, apply_overrides, customize_budget, get_budget, stable_hash
from bench.curves import curve_row, run_name, trial_log
from bench.data import Normalizer
from bench.errors import UserError
from bench.evaluation import Evaluator, wrap_env
from bench.export import EvalParts, policy_blob, save_blob
from bench.memory import memory_limit
from bench.pretrain import PolicySettings, build_policy, pretrain
from bench.registry import METHODS, SUITES
from bench.results import trial_id
from bench.rollout import Counters
from bench.seeding import derive_seed, seed_everything
from methods.base import EVAL_SAMPLER, TrialContext
from suites.base import map_leaves, stacked_spec, state_from_tensors, state_to_tensors

# the only columns that differ between identical runs
TIMING_COLUMNS = ("wall_s", "eval_s", "pretrain_s", "finished_at")
VOLATILE_COLUMNS = TIMING_COLUMNS + ("attempts",)  # ... and between runs where Ray lost a worker


@dataclass(frozen=True)
class TrialSpec:
    suite: str
    task: str
    method: str
    seed: int
    budget: str
    overrides: tuple[tuple[str, str], ...] = ()  # raw --set items (k, method.k, policy.k), sorted
    threads: int = 1
    device: str = "cpu"  # cpu | cuda | cuda:N | auto (cuda when available); see resolve_device
    checkpoint_dir: str = ""  # where the trial checkpoints at every evaluation ("" = never)
    memory_mb: float | None = None  # resident-memory limit of the trial's process (bench.memory)
    log: tuple[str, ...] = ()  # live loggers (bench.curves.LOGGERS)
    log_dir: str = ""  # where they write, one run per trial
    export_dir: str = ""  # where the final (and the pretrained) policy is exported ("" = nowhere)

    @property
    def label(self) -> str:
        return f"{self.suite}/{self.task}/{self.method}/seed{self.seed}"


def split_overrides(overrides: dict[str, str], method: str) -> tuple[dict[str, str], dict[str, str]]:
    """-> (method overrides, policy overrides) that apply to `method` (budget.* items: budget_overrides)."""
    mine, pol = {}, {}
    for k, v in overrides.items():
        head, _, rest = k.partition(".")
        if head == "budget" and rest:
            continue
        if head == "policy" and rest:
            pol[rest] = v
        elif rest and head == method:
            mine[rest] = v
        elif not rest:
            mine[k] = v
    return mine, pol


def resolve_budget(suite, name: str, overrides: dict[str, str]) -> Budget:
    """The named budget as the suite scales it, then the `--set budget.FIELD=VALUE` items."""
    over = {k.partition(".")[2]: v for k, v in overrides.items() if k.startswith("budget.")}
    return customize_budget(suite.budget(get_budget(name)), over)


def resolve_config(method_cls, suite, budget: Budget, overrides: dict[str, str], strict: bool = False):
    """defaults -> preset[suite family] -> preset[suite name] -> budget rollout size -> preset[init:*]
    -> user overrides. Unprefixed overrides apply only to methods that have the field."""
    cfg = method_cls.Config()
    names = {f.name for f in fields(cfg)}
    for key in (suite.family, suite.name):
        cfg = apply_overrides(cfg, method_cls.presets.get(key, {}))
    cfg = apply_overrides(cfg, {k: v for k, v in budget.rollout.items() if k in names})
    user = {k: v for k, v in overrides.items() if strict or k in names}
    prefix = f"{method_cls.name}."
    init = apply_overrides(cfg, user, strict=strict, prefix=prefix).__dict__.get("init")
    if init and f"init:{init}" in method_cls.presets:
        cfg = apply_overrides(cfg, method_cls.presets[f"init:{init}"])
    return apply_overrides(cfg, user, strict=strict, prefix=prefix)


def policy_settings(suite, task: str, policy_overrides: dict[str, str]) -> PolicySettings:
    return PolicySettings().with_overrides({**suite.policy_overrides(task), **policy_overrides})


def versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version(), "diffrl-bench": bench.__version__}
    for pkg in ("torch", "numpy", "gymnasium", "mujoco", "metaworld", "robosuite", "ray"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def resolve_device(name: str, local: bool = True) -> str:
    """'auto' -> 'cuda' when torch sees a GPU, else 'cpu'. Anything else must be a cpu or cuda device
    that torch can use here (UserError otherwise). local=False (a remote cluster's workers decide)
    checks only the name and leaves 'auto' as it is."""
    if name == "auto":
        return name if not local else "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        raise UserError(f"unknown device {name!r}; accepted: auto, cpu, cuda, cuda:N") from None
    if local and dev.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"device {name!r} requested but torch sees no CUDA GPU here; use --device cpu or auto")
    if dev.type not in ("cpu", "cuda"):
        raise UserError(f"unsupported device {name!r}; accepted: auto, cpu, cuda, cuda:N")
    return name


def move_nets(method, device: str) -> None:
    """Put every network of a method on `device`: policies move only their networks (see
    DiffusionPolicy.to_device), critics and frozen copies move whole. Optimizers keep working:
    .to() swaps parameter data in place."""
    for v in vars(method).values():
        if hasattr(v, "to_device"):
            v.to_device(device)
        elif isinstance(v, torch.nn.Module):
            v.to(device)


def run_trial(spec: TrialSpec, git_rev: str = "") -> dict[str, Any]:
    """Run a trial; never raises. -> {"spec", "status", "records", "meta", "error"}."""
    t0 = time.perf_counter()
    meta = {"versions": versions(), "git_rev": git_rev, "hardware": f"{platform.machine()} {spec.threads} thread(s)"}
    try:
        meta["device"] = resolve_device(spec.device)
        with memory_limit(spec.memory_mb):
            records, more, resumed, curve = _run(spec, t0)
        meta.update(more)
        return {"spec": spec, "status": "ok", "records": records, "meta": meta, "error": "", "resumed_at": resumed,
                "curve": curve}
    except Exception as exc:  # a failing trial is recorded, never fatal to the sweep
        err = f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"
        return {"spec": spec, "status": "failed", "records": [], "meta": meta, "error": err,
                "wall_s": time.perf_counter() - t0}


def trial_config(spec: TrialSpec):
    suite = SUITES.get(spec.suite)()
    method_cls = METHODS.get(spec.method)
    budget = resolve_budget(suite, spec.budget, dict(spec.overrides))
    m_over, p_over = split_overrides(dict(spec.overrides), spec.method)
    cfg = resolve_config(method_cls, suite, budget, m_over)
    if getattr(cfg, "init", "pretrained") == "scratch":
        p_over = {**method_cls.scratch_policy, **p_over}
    settings = policy_settings(suite, spec.task, p_over)
    return suite, method_cls, budget, cfg, settings


def config_hash(spec: TrialSpec) -> str:
    suite, _, budget, cfg, settings = trial_config(spec)
    return stable_hash({"method": asdict(cfg), "policy": settings.as_key(), "budget": asdict(budget),
                        "spec": asdict(settings.chunk.apply(suite.spec(spec.task)))})


def pretrain_args(spec: TrialSpec, device: str = "cpu") -> tuple:
    """The arguments of `bench.pretrain.pretrain` (and `pretrained_entry`) for this trial's shared
    pretrained policy: (suite, task, policy-facing spec, family, settings, steps, demos, seed, device)."""
    suite, method_cls, budget, _, settings = trial_config(spec)
    env_spec = stacked_spec(settings.chunk.apply(suite.spec(spec.task)))
    return (suite, spec.task, env_spec, method_cls.policy, settings, budget.pretrain_steps, budget.demo_episodes,
            derive_seed(spec.suite, spec.task, spec.seed, "pretrain"), device)


def _build(spec: TrialSpec):
    torch.set_num_threads(spec.threads)
    device = resolve_device(spec.device)
    suite, method_cls, budget, cfg, settings = trial_config(spec)
    raw_spec = settings.chunk.apply(suite.spec(spec.task))
    env_spec = stacked_spec(raw_spec)  # what the policy sees
    gen = seed_everything(derive_seed(spec.suite, spec.task, spec.method, spec.seed, "torch"))

    from_scratch = getattr(cfg, "init", "pretrained") == "scratch"
    if from_scratch:
        policy = build_policy(method_cls.policy, settings, env_spec)
        # raw observations, as a standard PPO: dividing gym's by the fixed obs box (10) kept PPO from
        # scratch at a third of SB3's Hopper return (docs/ppo-scratch-vs-sb3.md)
        d = env_spec.obs_dim
        normalizer = Normalizer.from_bounds((-1.0,) * d, (1.0,) * d, env_spec.act_dim)
        pre_info, pretrain_s = {"init": "scratch", "observations": "raw"}, 0.0
    else:
        policy, normalizer, pre_info, pretrain_s = pretrain(*pretrain_args(spec, device))
    counters = Counters()
    env = suite.make_env(spec.task, method_cls.n_envs(cfg), derive_seed(spec.suite, spec.task, spec.seed, "env"))
    env = wrap_env(env, raw_spec)
    ctx = TrialContext(suite, spec.task, env_spec, budget, spec.seed, env, normalizer, policy, gen, counters,
                       derive_seed(spec.suite, spec.task, spec.seed, "groups"), not from_scratch,
                       env_seed=derive_seed(spec.suite, spec.task, spec.seed, "env"))
    ctx.raw_spec = raw_spec
    ctx.pretrain_seed = derive_seed(spec.suite, spec.task, spec.seed, "pretrain")
    ctx.pretrain_holdout = settings.pretrain.holdout
    policy.to_device(device)  # before the method copies it (frozen copies land on the device too)
    method = method_cls(cfg, ctx)
    move_nets(method, device)  # critics and anything else the method built
    return method, ctx, cfg, settings, pre_info, pretrain_s


def build_method(spec: TrialSpec):
    """The method of a trial, set up exactly as run_trial sets it up (config, seeds, pretrained or fresh
    policy, training env) but not yet fine-tuned. -> (method, ctx); the caller closes ctx.env."""
    method, ctx, *_ = _build(spec)
    return method, ctx


def _run(spec: TrialSpec, t0: float):
    chash = config_hash(spec)
    method, ctx, cfg, settings, pre_info, pretrain_s = _build(spec)
    suite, env_spec, budget = ctx.suite, ctx.spec, ctx.budget
    policy, normalizer, counters, env = ctx.policy, ctx.normalizer, ctx.counters, ctx.env
    evaluator = Evaluator(suite, spec.task, ctx.raw_spec, budget.eval_episodes, spec.seed)
    records: list[dict[str, Any]] = []
    curve: list[dict[str, Any]] = []  # one row per iteration (bench.curves)
    nfe_eval = 0

    def evaluate_now(iteration: int, metrics: dict[str, float]):
        nonlocal nfe_eval
        nfe_before = policy.nfe
        # common random numbers: every evaluation of a trial uses the same states and the same noise,
        # so differences between evaluation points are not sampling noise
        saved = ctx.generator
        ctx.generator = evaluator.generator
        te = time.perf_counter()
        rets, succ, eval_steps = evaluator.run(normalizer, lambda o: method.act(o, env_spec.eval_deterministic))
        ctx.generator = saved
        nfe_eval += policy.nfe - nfe_before
        norm = suite.normalized_score(spec.task, rets, succ)
        records.append({
            "eval_index": len(records), "iteration": iteration, "env_steps": counters.env_steps,
            "wall_s": time.perf_counter() - t0, "nfe": policy.nfe - nfe_eval, "grad_steps": counters.grad_steps,
            "episodes_seen": counters.episodes, "return_mean": float(rets.mean()), "return_std": float(rets.std()),
            "success_rate": float(succ.mean()), "normalized_score": float(norm.mean()),
            "eval_episodes": len(rets), "eval_sampler": method.eval_sampler, "eval_env_steps": eval_steps,
            "eval_s": time.perf_counter() - te,
            "pretrain_s": pretrain_s,  # seconds this trial spent building the shared pretrained policy
            "metrics": {k: float(v) for k, v in metrics.items()},
        })

    tid = trial_id({**asdict(spec), "config_hash": chash})
    files = {}
    if spec.export_dir and "cache_key" in pre_info:  # before a checkpoint replaces the pretrained weights
        # the shared checkpoint, with the harness's own evaluation sampler (not the method's)
        harness_parts = EvalParts(EVAL_SAMPLER if method.policy == "diffusion" else None)
        files["pretrained_policy_file"] = export(spec, ctx, f"pretrained-{method.policy}-{pre_info['cache_key']}",
                                                 method.policy, harness_parts,
                                                 {"suite": spec.suite, "task": spec.task, "seed": spec.seed,
                                                  "pretrain": pre_info})
    ckpt = checkpoint_path(spec, chash)
    saved = load_checkpoint(ckpt, method, ctx) if ckpt else None
    resume_exact = True
    if saved is None:
        evaluate_now(0, {})
        next_eval, iteration = budget.eval_every, 0
        ctx.begin_segment(0)  # fresh seeded episodes; from here on they run to their natural end
        if ckpt:
            save_checkpoint(ckpt, method, ctx, records, next_eval, iteration, nfe_eval, time.perf_counter() - t0,
                            curve)
    else:
        records, next_eval, iteration, nfe_eval = saved["records"], saved["next_eval"], saved["iteration"], \
            saved["nfe_eval"]
        curve = saved.get("curve", [])
        t0 = time.perf_counter() - saved["wall_s"]
        resume_exact = ctx.restore_training_state(state_from_tensors(saved.get("training")), len(records) - 1)
    with trial_log(spec.log, spec.log_dir, run_name(tid), {**asdict(cfg), "config_hash": chash}, curve) as log:
        while counters.env_steps < budget.env_steps:
            metrics = method.train_iteration()
            iteration += 1
            bad = [k for k, v in metrics.items() if not math.isfinite(v)]
            if bad:
                raise FloatingPointError(f"non-finite {', '.join(bad)} at iteration {iteration}")
            curve.append(curve_row(iteration, counters, time.perf_counter() - t0, policy.nfe - nfe_eval, metrics))
            if log:
                log.log(curve[-1])
            if counters.env_steps >= next_eval or counters.env_steps >= budget.env_steps:
                evaluate_now(iteration, metrics)
                if log:
                    log.log_eval(records[-1])
                next_eval = next_eval_after(counters.env_steps, next_eval, budget.eval_every)
                if ckpt:
                    save_checkpoint(ckpt, method, ctx, records, next_eval, iteration, nfe_eval,
                                    time.perf_counter() - t0, curve)
    env.close(), evaluator.close()
    if spec.export_dir:
        final = {k: records[-1][k] for k in ("env_steps", "normalized_score", "success_rate", "return_mean",
                                             "eval_episodes")}
        files["policy_file"] = export(spec, ctx, run_name(tid), method.policy, method.eval_parts(),
                                      {"trial_id": tid, "suite": spec.suite, "task": spec.task, "method": spec.method,
                                       "seed": spec.seed, "budget": spec.budget, "config_hash": chash,
                                       "eval_sampler": method.eval_sampler, "final_evaluation": final})
    for r in records:  # a resumed trial's build time is its first process's
        r["pretrain_s"] = records[0]["pretrain_s"]
    meta = {"config_hash": chash, "config": asdict(cfg), "policy_settings": settings.as_key(),
            "pretrain": pre_info, "eval_rule": suite.eval_rule, "budget_spec": asdict(budget),
            "resume_exact": resume_exact, **files}
    return records, meta, (None if saved is None else saved["counters"]["env_steps"]), curve


def export(spec: TrialSpec, ctx, stem: str, family: str, parts, provenance: dict[str, Any]) -> str:
    """The trial's policy as it is now, exported under spec.export_dir -> its path relative to the results."""
    blob = policy_blob(family, ctx.policy, ctx.normalizer, parts, ctx.spec, ctx.raw_spec, ctx.spec.eval_deterministic,
                       provenance)
    return f"{Path(spec.export_dir).name}/{save_blob(Path(spec.export_dir), stem, blob)}"


def next_eval_after(env_steps: int, next_eval: int, eval_every: int) -> int:
    """The first evaluation threshold past env_steps (thresholds are multiples of eval_every)."""
    while next_eval <= env_steps:
        next_eval += eval_every
    return next_eval


def checkpoint_path(spec: TrialSpec, chash: str) -> Path | None:
    if not spec.checkpoint_dir:
        return None
    key = stable_hash([spec.suite, spec.task, spec.method, spec.seed, spec.budget, chash], n=20)
    return Path(spec.checkpoint_dir) / f"{key}.pt"


def save_checkpoint(path: Path, method, ctx, records, next_eval, iteration, nfe_eval, wall_s, curve) -> None:
    """Everything the trial loop needs to continue bit for bit from this evaluation point; atomic."""
    state = {"method": method.state_dict(), "generator": ctx.generator.get_state(),
             "counters": dict(vars(ctx.counters)), "records": records, "curve": curve, "next_eval": next_eval,
             "iteration": iteration, "nfe_eval": nfe_eval, "wall_s": wall_s, "nfe": ctx.policy.nfe,
             "rng": (torch.get_rng_state(), state_to_tensors(np.random.get_state()), random.getstate()),
             "training": state_to_tensors(ctx.training_state())}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    # numpy scalars -> Python numbers: torch.load(weights_only=True) reads tensors, containers, scalars
    torch.save(map_leaves(state, lambda v: v.item() if isinstance(v, np.generic) else v), tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, method, ctx) -> dict | None:
    if not path.exists():
        return None
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")  # never unpickles objects
    except Exception:  # a checkpoint torn by a crash (or tampered with) is ignored: the trial restarts
        return None
    method.load_state_dict(state["method"])
    ctx.generator.set_state(state["generator"])
    vars(ctx.counters).update(state["counters"])
    ctx.policy.nfe = state["nfe"]
    torch.set_rng_state(state["rng"][0]), np.random.set_state(state_from_tensors(state["rng"][1]))
    random.setstate(state["rng"][2])
    return state


def validate_spec(spec: TrialSpec) -> None:
    """Raise UserError for a spec that cannot run (checked when the grid is built)."""
    suite = SUITES.get(spec.suite)()
    suite.resolve_tasks(spec.task)
    m_over, p_over = split_overrides(dict(spec.overrides), spec.method)
    method_cls = METHODS.get(spec.method)
    resolve_config(method_cls, suite, resolve_budget(suite, spec.budget, dict(spec.overrides)), m_over)
    policy_settings(suite, spec.task, p_over)
    if method_cls.needs_group_resets and not getattr(suite, "supports_group_resets", True):
        raise UserError(f"method {spec.method!r} needs identical-state group resets, which suite {spec.suite!r} lacks")
