"""One trial = (suite, task, method, seed, budget): pretrain (cached) -> fine-tune -> evaluate on a
schedule -> records. Runs the same in-process (serial) or inside a Ray worker."""

from __future__ import annotations

import math
import platform
import time
import traceback
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

import bench
from bench import timing
from bench.checkpoint import checkpoint_path, load_checkpoint, save_checkpoint
from bench.curves import curve_row, run_name, trial_log
from bench.data import Normalizer
from bench.device import move_nets, resolve_device
from bench.evaluation import Evaluator
from bench.export import EvalParts, act_with, policy_blob, save_blob
from bench.memory import memory_limit
from bench.method import COMMON_SAMPLERS, EVAL_SAMPLER, TrialContext
from bench.numerics import cpu_model, fingerprint
from bench.overrides import config_hash, resolve_trial, variant_label  # noqa: F401 (config_hash: re-exported)
from bench.pretrain import build_policy, pretrain
from bench.progress import Ticker, note
from bench.results import trial_id
from bench.rollout import Counters
from bench.seeding import derive_seed, seed_everything
from bench.spec import TrialResult, TrialSpec
from bench.suite import state_from_tensors, wrap_env

PROGRESS_EVERY_S = 30.0  # seconds between a running trial's progress lines (stderr, forwarded by Ray)


def versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version(), "diffrl-bench": bench.__version__}
    for pkg in ("torch", "numpy", "gymnasium", "mujoco", "metaworld", "robosuite", "ray"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def run_trial(spec: TrialSpec, git_rev: str = "") -> TrialResult:
    """Run a trial; never raises: a failure is a result with status "failed" and its traceback."""
    t0 = time.perf_counter()
    meta = {"versions": versions(), "git_rev": git_rev, "numerics": fingerprint(),
            "hardware": f"{platform.machine()} {cpu_model() or 'CPU'} {spec.threads} thread(s)"}
    try:
        meta["variant"] = variant_label(spec)
        meta["device"] = resolve_device(spec.device)
        with memory_limit(spec.memory_mb):
            records, more, resumed, curve = _run(spec, t0)
        meta.update(more)
        return TrialResult(spec, "ok", records, meta, curve=curve, resumed_at=resumed)
    except Exception as exc:  # a failing trial is recorded, never fatal to the sweep
        err = f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"
        return TrialResult.failed(spec, err, meta, wall_s=time.perf_counter() - t0)


def pretrain_args(spec: TrialSpec, device: str = "cpu") -> tuple:
    """`resolve_trial(spec).pretrain_args(device)`: the arguments of `bench.pretrain.pretrain`."""
    return resolve_trial(spec).pretrain_args(device)


def _build(spec: TrialSpec):
    torch.set_num_threads(spec.threads)
    device = resolve_device(spec.device)
    plan = resolve_trial(spec)  # resolved once: everything below reads it
    suite, method_cls, budget, cfg, settings = plan.suite, plan.method_cls, plan.budget, plan.cfg, plan.settings
    env_spec, policy_spec = plan.env_spec, plan.policy_spec
    gen = seed_everything(derive_seed(spec.suite, spec.task, spec.method, spec.seed, "torch"))

    from_scratch = plan.from_scratch
    if from_scratch:
        policy = build_policy(method_cls.policy_family, settings, policy_spec)
        # raw observations, as a standard PPO: dividing gym's by the fixed obs box (10) kept PPO from
        # scratch at a third of SB3's Hopper return (docs/notes/ppo-scratch-vs-sb3.md)
        d = policy_spec.obs_dim
        normalizer = Normalizer.from_bounds((-1.0,) * d, (1.0,) * d, policy_spec.act_dim)
        pre_info, pretrain_s = {"init": "scratch", "observations": "raw"}, 0.0
    else:
        policy, normalizer, pre_info, pretrain_s = pretrain(*plan.pretrain_args(device))
    counters = Counters()
    env = suite.make_env(spec.task, method_cls.n_envs(cfg), derive_seed(spec.suite, spec.task, spec.seed, "env"))
    env = wrap_env(env, env_spec)
    ctx = TrialContext(suite=suite, task=spec.task, policy_spec=policy_spec, budget=budget, seed=spec.seed, env=env,
                       normalizer=normalizer, policy=policy, generator=gen, counters=counters,
                       group_state_seed=derive_seed(spec.suite, spec.task, spec.seed, "groups"),
                       pretrained=not from_scratch, env_seed=derive_seed(spec.suite, spec.task, spec.seed, "env"),
                       env_spec=env_spec, pretrain_seed=plan.pretrain_seed,
                       pretrain_config=settings.pretrain)
    policy.to_device(device)  # before the method copies it (frozen copies land on the device too)
    method = method_cls(cfg, ctx)
    move_nets(method, device)  # critics and anything else the method built
    return method, ctx, plan, pre_info, pretrain_s


def build_method(spec: TrialSpec):
    """The method of a trial, set up exactly as run_trial sets it up (config, seeds, pretrained or fresh
    policy, training env, its first segment begun) but not yet fine-tuned: its train_iteration calls give
    the trial's curve. -> (method, ctx); the caller closes ctx.env."""
    method, ctx, *_ = _build(spec)
    ctx.begin_segment(0)  # as a fresh trial does after its env-step-0 evaluation (a separate env)
    return method, ctx


def _run(spec: TrialSpec, t0: float):
    method, ctx, plan, pre_info, pretrain_s = _build(spec)
    chash, cfg, settings = plan.config_hash, plan.cfg, plan.settings
    suite, policy_spec, budget = ctx.suite, ctx.policy_spec, ctx.budget
    policy, normalizer, counters, env = ctx.policy, ctx.normalizer, ctx.counters, ctx.env
    evaluator = Evaluator(suite, spec.task, ctx.env_spec, budget.eval_episodes, spec.seed, budget.last_eval_episodes)
    records: list[dict[str, Any]] = []
    curve: list[dict[str, Any]] = []  # one row per iteration (bench.curves)
    nfe_eval = 0

    def evaluate_now(iteration: int, metrics: dict[str, float], last: bool = False):
        nonlocal nfe_eval
        nfe_before = policy.nfe
        # common random numbers: every evaluation of a trial uses the same states and the same noise (the
        # evaluator's generator, passed explicitly), so differences between evaluation points are not
        # sampling noise
        te = time.perf_counter()
        with timing.scope("eval"):
            rets, succ, eval_steps = evaluator.run(
                normalizer, lambda o: method.act(o, policy_spec.eval_deterministic, evaluator.generator), last)
            norm = suite.normalized_score(spec.task, rets, succ)
            common = COMMON_SAMPLERS[method.policy_family]
            if common == method.eval_sampler:  # the method's own sampler is its family's common one
                c_rets, c_succ, c_norm = rets, succ, norm
            else:  # the same states and noise under the common sampler
                parts = method.common_parts()
                c_rets, c_succ, _ = evaluator.run(normalizer, lambda o: act_with(
                    policy, parts, o, evaluator.generator, policy_spec.eval_deterministic), last)
                c_norm = suite.normalized_score(spec.task, c_rets, c_succ)
        nfe_eval += policy.nfe - nfe_before
        records.append({
            "eval_index": len(records), "iteration": iteration, "env_steps": counters.env_steps,
            "wall_s": time.perf_counter() - t0, "nfe": policy.nfe - nfe_eval, "grad_steps": counters.grad_steps,
            "episodes_seen": counters.episodes, "return_mean": float(rets.mean()), "return_std": float(rets.std()),
            "success_rate": float(succ.mean()), "normalized_score": float(norm.mean()),
            "eval_episodes": len(rets), "eval_sampler": method.eval_sampler, "eval_env_steps": eval_steps,
            "eval_s": time.perf_counter() - te, "common_sampler": common, "common_score": float(c_norm.mean()),
            "common_success_rate": float(c_succ.mean()), "common_return_mean": float(c_rets.mean()),
            "pretrain_s": pretrain_s,  # seconds this trial spent building the shared pretrained policy
            "metrics": {k: float(v) for k, v in metrics.items()},
        })

    tid = trial_id({**asdict(spec), "config_hash": chash})
    files = {}
    if spec.export_dir and "cache_key" in pre_info:  # before a checkpoint replaces the pretrained weights
        # the shared checkpoint, with the harness's own evaluation sampler (not the method's)
        harness_parts = EvalParts(EVAL_SAMPLER if method.policy_family == "diffusion" else None)
        stem = f"pretrained-{method.policy_family}-{pre_info['cache_key']}"
        files["pretrained_policy_file"] = export(spec, ctx, stem, method.policy_family, harness_parts,
                                                 {"suite": spec.suite, "task": spec.task, "seed": spec.seed,
                                                  "pretrain": pre_info})
    ckpt = checkpoint_path(spec, chash)
    saved, discarded = load_checkpoint(ckpt, method, ctx) if ckpt else (None, None)
    if discarded:
        note(f"{spec.label}: its checkpoint was discarded: {discarded}")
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
    ticker = Ticker(spec.label, budget.env_steps, "env steps", every_s=PROGRESS_EVERY_S, upper_bound=False)
    planned = method.planned_iterations()
    with trial_log(spec.log, spec.log_dir, run_name(tid), {**asdict(cfg), "config_hash": chash}, curve) as log:
        if log and saved is None:
            log.log_eval(records[0])  # the pretrained policy's evaluation, at env step 0
        while counters.env_steps < budget.env_steps:
            metrics = method.train_iteration()
            iteration += 1
            ticker.tick(counters.env_steps, progress_detail(iteration, planned, metrics, records[-1]))
            bad = [k for k, v in metrics.items() if not math.isfinite(v)]
            if bad:
                raise FloatingPointError(f"non-finite {', '.join(bad)} at iteration {iteration}")
            curve.append(curve_row(iteration, counters, time.perf_counter() - t0, policy.nfe - nfe_eval, metrics))
            if log:
                log.log(curve[-1])
            if counters.env_steps >= next_eval or counters.env_steps >= budget.env_steps:
                evaluate_now(iteration, metrics, last=counters.env_steps >= budget.env_steps)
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
        final["eval_envs"] = evaluator.env.num_envs
        files["policy_file"] = export(spec, ctx, run_name(tid), method.policy_family, method.eval_parts(),
                                      {"trial_id": tid, "suite": spec.suite, "task": spec.task, "method": spec.method,
                                       "seed": spec.seed, "budget": spec.budget, "config_hash": chash,
                                       "eval_sampler": method.eval_sampler, "final_evaluation": final})
    for r in records:  # a resumed trial's build time is its first process's
        r["pretrain_s"] = records[0]["pretrain_s"]
    meta = {"config_hash": chash, "config": asdict(cfg), "policy_settings": settings.as_key(method.policy_family),
            "pretrain": pre_info, "eval_rule": suite.eval_rule, "budget_spec": asdict(budget),
            "resume_exact": resume_exact, **({"checkpoint_discarded": discarded} if discarded else {}), **files}
    return records, meta, (None if saved is None else saved["counters"]["env_steps"]), curve


def progress_detail(iteration: int, planned: int, metrics: dict[str, float], last_eval: dict[str, Any]) -> str:
    """The tail of a trial's progress line: the iteration, the last training episodes, the latest evaluation."""
    parts = [f"iteration {iteration}/{'' if iteration > planned else '≥'}{max(planned, iteration)}"]
    if "train_return" in metrics:
        parts.append(f"training return {metrics['train_return']:.3g}")
    if "train_success" in metrics:
        parts.append(f"success {metrics['train_success']:.2f}")
    parts.append(f"latest evaluation {last_eval['normalized_score']:.1f} at env step {last_eval['env_steps']:,}")
    return ", ".join(parts)


def export(spec: TrialSpec, ctx, stem: str, family: str, parts, provenance: dict[str, Any]) -> str:
    """The trial's policy as it is now, exported under spec.export_dir -> its path relative to the results."""
    blob = policy_blob(family, ctx.policy, ctx.normalizer, parts, ctx.policy_spec, ctx.env_spec,
                       ctx.policy_spec.eval_deterministic, provenance)
    return f"{Path(spec.export_dir).name}/{save_blob(Path(spec.export_dir), stem, blob)}"


def next_eval_after(env_steps: int, next_eval: int, eval_every: int) -> int:
    """The first evaluation threshold past env_steps (thresholds are multiples of eval_every)."""
    while next_eval <= env_steps:
        next_eval += eval_every
    return next_eval


