"""`bench check`: the contract checks of the registry-parametrized tests, runnable on your own method or
suite (as gymnasium's `check_env` and SB3's `check_env`). Each check raises `CheckFailed` with a line that
says what to fix; `run_checks` runs a list of them and reports each.

    bench check --method my_method     declares its contract, a smoke trial on each toy task, bit-for-bit
                                       determinism, a checkpoint round trip, every attribute checkpointed
    bench check --suite my_suite       spec consistency, task resolution, identical-state resets and the
                                       chunk-step shapes, a smoke trial of one method on it
"""

from __future__ import annotations

import io
import math
import tempfile
from collections.abc import Callable
from dataclasses import fields, is_dataclass

import numpy as np
import torch

from bench.config import BUDGETS, Budget, get_budget, stable_hash
from bench.overrides import policy_settings
from bench.pretrain import FAMILIES
from bench.registry import METHODS, SUITES
from bench.spec import TIMING_COLUMNS, TrialResult, TrialSpec
from bench.suite import EnvSpec, Suite


class CheckFailed(AssertionError):
    """A contract check that failed; its message says what to fix."""


def require(cond: bool, message: str) -> None:
    if not cond:
        raise CheckFailed(message)


# --- methods ----------------------------------------------------------------------------------------


def method_contract(name: str) -> None:
    """The class declares what the harness reads: a frozen-dataclass Config with defaults, a policy family,
    presets over its own fields, rollout fields its config has (else the budget cannot size its rollout)."""
    cls = METHODS.get(name)
    require(cls.name == name, f"{cls.__name__}.name is {cls.name!r}, registered as {name!r}")
    require(cls.policy_family in FAMILIES, f"policy_family {cls.policy_family!r} is not one of {sorted(FAMILIES)}")
    require(is_dataclass(cls.Config), "Config must be a dataclass (frozen, every field with a default)")
    cfg = cls.Config()
    names = {f.name for f in fields(cfg)}
    require(cls.n_envs(cfg) >= 1, "n_envs(cfg) must be at least 1")
    for key, preset in cls.presets.items():
        unknown = sorted(set(preset) - names)
        require(not unknown, f"preset {key!r} sets {unknown}, which are not fields of {cls.Config.__name__}")
    stable_hash(cfg)  # JSON-able: part of every trial id
    missing = sorted(set(cls.rollout_fields) - names)
    require(not missing, f"rollout_fields {missing} are not fields of {cls.Config.__name__}: add them (the budget "
                         "sets them, so every method of a sweep collects the same per iteration) or declare "
                         "rollout_fields without them")


def untimed(records: list[dict]) -> list[dict]:
    """A trial's records without the columns that differ between identical runs."""
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in records]


def method_smoke(name: str, task: str, result: TrialResult | None = None) -> TrialResult:
    """A smoke trial on toy `task` runs and writes well-formed rows; -> the trial's result."""
    from bench.trial import run_trial

    result = result or run_trial(TrialSpec("toy", task, name, 0, "smoke"))
    last = result.error.strip().splitlines()[-1:]
    require(result.ok, f"the smoke trial failed: {last}")
    recs, cls = result.records, METHODS.get(name)
    budget = SUITES.get("toy")().budget(get_budget("smoke"))
    require(len(recs) >= 2, "a trial needs an evaluation at env step 0 and at least one after training")
    require(recs[0]["env_steps"] == 0 and recs[0]["grad_steps"] == 0, "the first evaluation must precede training")
    require(recs[-1]["env_steps"] >= budget.env_steps, "the trial stopped before its budget")
    act_steps = SUITES.get("toy")().spec(task).act_steps
    over = budget.env_steps + cls.n_envs(cls.Config(**result.meta["config"])) * act_steps
    require(recs[-1]["env_steps"] <= over, "the trial ran more than one vector step past its budget: collect "
                                           "through ctx.step_collector() or group_rollout, which stop at it")
    require(recs[-1]["nfe"] > 0, "no forward passes counted: sample through the policy (ctx.policy)")
    require(bool(recs[-1]["metrics"]), "train_iteration returned no metrics")
    for r in recs:
        bad = [k for k, v in r["metrics"].items() if not math.isfinite(v)]
        require(not bad, f"non-finite metrics {bad}")
    return result


def method_deterministic(name: str, task: str, first: TrialResult | None = None) -> None:
    """The same spec run twice, the second in an empty cache (building demos and the checkpoint anew), gives
    the same rows bit for bit, timings aside."""
    import os

    from bench.trial import run_trial

    spec = TrialSpec("toy", task, name, 0, "smoke")
    first = first or run_trial(spec)
    old = os.environ.get("DIFFRL_BENCH_CACHE")
    with tempfile.TemporaryDirectory() as cache:
        os.environ["DIFFRL_BENCH_CACHE"] = cache
        try:
            second = run_trial(spec)
        finally:
            if old is None:
                del os.environ["DIFFRL_BENCH_CACHE"]
            else:
                os.environ["DIFFRL_BENCH_CACHE"] = old
    require(second.ok, "the second run failed")
    require(untimed(first.records) == untimed(second.records),
            "two runs of one spec differ: draw every random number from ctx.generator (or seeded generators), "
            "never from global RNGs or the clock")


def same_state(a, b, path: str = "state") -> None:
    """Two state_dict() trees are equal: tensors bit for bit, containers key by key, the rest by ==."""
    if isinstance(a, torch.Tensor):
        require(isinstance(b, torch.Tensor) and torch.equal(a, b), f"{path} differs after a reload")
    elif isinstance(a, dict):
        require(isinstance(b, dict) and set(a) == set(b), f"{path} has other keys after a reload")
        for k in a:
            same_state(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        require(type(a) is type(b) and len(a) == len(b), f"{path} differs after a reload")
        for i, (x, y) in enumerate(zip(a, b)):
            same_state(x, y, f"{path}[{i}]")
    else:
        require(a == b, f"{path} differs after a reload")


def method_checkpoint_roundtrip(name: str, task: str) -> None:
    """state_dict() after an iteration (every trainable parameter perturbed as well) loads into a fresh
    instance that then acts identically; every attribute is checkpointed or declared `transient`."""
    from bench.trial import build_method

    spec = TrialSpec("toy", task, name, 0, "smoke")
    trained, ctx_a = build_method(spec)
    fresh, ctx_b = build_method(spec)
    try:
        require(trained.sampler_label() == trained.eval_sampler,
                f"eval_sampler is {trained.eval_sampler!r} but the evaluation runs {trained.sampler_label()!r}: "
                "set eval_sampler to match eval_sampler_config()")
        trained.train_iteration()
        saved = trained.state_dict()
        left = [k for k, v in vars(trained).items()
                if k not in ("ctx", "cfg") and k not in saved and v is not ctx_a.policy and k not in trained.transient]
        require(not left, f"attributes {left} are neither checkpointed (state_dict) nor declared in `transient`")
        gen = torch.Generator().manual_seed(7)
        modules = [ctx_a.policy] + [v for v in vars(trained).values() if isinstance(v, torch.nn.Module)]
        with torch.no_grad():
            for p in {id(p): p for m in modules for p in m.parameters() if p.requires_grad}.values():
                p.add_(0.05 * torch.randn(p.shape, generator=gen, dtype=p.dtype))
        buf = io.BytesIO()
        torch.save(trained.state_dict(), buf)
        buf.seek(0)
        raw = ctx_b.env.reset(np.arange(16) + 12345)
        obs = ctx_b.normalizer.obs(torch.as_tensor(raw, dtype=torch.float32))

        def act(method, ctx, deterministic):
            ctx.generator.manual_seed(2024)
            with torch.inference_mode():
                return method.act(obs, deterministic).clone()

        require(not torch.equal(act(trained, ctx_a, True), act(fresh, ctx_b, True)),
                "perturbing the method's networks left act() unchanged: does act() use them?")
        fresh.load_state_dict(torch.load(buf, weights_only=False))
        for deterministic in (True, False):
            require(torch.equal(act(trained, ctx_a, deterministic), act(fresh, ctx_b, deterministic)),
                    "a reloaded checkpoint acts differently: some state is missing from state_dict()")
        same_state(trained.state_dict(), fresh.state_dict())
    finally:
        ctx_a.env.close(), ctx_b.env.close()


# --- suites -----------------------------------------------------------------------------------------


def suite_spec(name: str) -> None:
    """Tasks, defaults, presets, every task's EnvSpec, normalization, and every budget as the suite runs it."""
    cls = SUITES.get(name)
    suite = cls()
    require(isinstance(suite, Suite) and cls.name == name, f"{cls.__name__} must subclass Suite, name {name!r}")
    tasks = tuple(suite.tasks)
    require(bool(tasks) and len(set(tasks)) == len(tasks), "tasks must be a non-empty tuple of distinct names")
    require(bool(suite.default_tasks) and set(suite.default_tasks) <= set(tasks), "default_tasks must be tasks")
    require(bool(suite.eval_rule), "eval_rule must state the evaluation protocol in one line")
    for task in tasks:
        spec = suite.spec(task)
        require(isinstance(spec, EnvSpec) and spec.task == task, f"spec({task!r}) must be an EnvSpec of that task")
        require(spec.obs_dim >= 1 and spec.act_dim >= 1 and spec.max_episode_steps >= 1, f"{task}: empty dims")
        require(1 <= spec.act_steps <= spec.horizon_steps, f"{task}: need 1 <= act_steps <= horizon_steps")
        require(spec.score in ("success", "return"), f"{task}: score must be 'success' or 'return'")
        if spec.score == "return":
            require(spec.return_expert > spec.return_random, f"{task}: return_expert must exceed return_random")
        policy_settings(suite, task, {})
        stable_hash(suite.demo_provenance(task))
        norm = suite.normalized_score(task, np.array([spec.return_random, spec.return_expert]), np.array([False, True]))
        require(norm.shape == (2,) and bool(np.all(np.isfinite(norm))), f"{task}: normalized_score must be finite")
    for bname, budget in BUDGETS.items():
        b = suite.budget(budget)
        require(isinstance(b, Budget) and b.name == bname, f"budget({bname!r}) must return that Budget")
        require(0 < b.eval_every <= b.env_steps, f"budget {bname}: need 0 < eval_every <= env_steps")


def suite_env_contract(name: str, tasks: list[str] | None = None) -> None:
    """Identical state ids give bitwise-identical starts across env instances and seeds; a chunk step
    returns per-env arrays of the documented shapes."""
    suite = SUITES.get(name)()
    for task in tasks or suite.default_tasks[:1]:
        spec = suite.spec(task)
        env, other = suite.make_env(task, 4, seed=0), suite.make_env(task, 1, seed=99)
        try:
            obs = env.reset(np.array([5, 5, 9, 9]))
            require(obs.shape == (4, spec.obs_dim), f"{task}: reset must return (n_envs, obs_dim)")
            require(np.array_equal(obs[0], obs[1]) and np.array_equal(obs[2], obs[3]),
                    f"{task}: envs reset with the same state id must start bitwise identical")
            require(not np.array_equal(obs[0], obs[2]), f"{task}: different state ids gave the same start")
            require(np.array_equal(other.reset(np.array([5]))[0], obs[0]),
                    f"{task}: a state id must give the same start whatever the env's seed")
            res = env.step_chunk(np.zeros((4, spec.act_steps, spec.act_dim)))
            require(res.obs.shape == res.final_obs.shape == (4, spec.obs_dim), f"{task}: step obs shapes")
            for a in (res.reward, res.terminated, res.truncated, res.success, res.steps):
                require(a.shape == (4,), f"{task}: ChunkStep fields must be (n_envs,) arrays")
            require(bool(np.all((res.steps >= 1) & (res.steps <= spec.act_steps))), f"{task}: steps out of range")
            require(not np.any(res.terminated & res.truncated), f"{task}: an episode cannot end both ways")
        finally:
            env.close(), other.close()


def suite_smoke(name: str, method: str = "gaussian_ppo") -> None:
    from bench.trial import run_trial

    suite = SUITES.get(name)()
    result = run_trial(TrialSpec(name, suite.default_tasks[0], method, 0, "smoke"))
    last = result.error.strip().splitlines()[-1:]
    require(result.ok, f"a {method} smoke trial failed: {last}")


# --- running them -----------------------------------------------------------------------------------


def method_checks(name: str) -> list[tuple[str, Callable[[], object]]]:
    METHODS.get(name)  # unknown names: one line, exit 2
    task = max(SUITES.get("toy").tasks, key=lambda t: SUITES.get("toy")().spec(t).max_episode_steps)
    smoke: dict = {}
    return [("contract", lambda: method_contract(name)),
            *((f"smoke trial on toy/{t}", lambda t=t: smoke.setdefault(t, method_smoke(name, t)))
              for t in SUITES.get("toy").tasks),
            ("determinism", lambda: method_deterministic(name, task, smoke.get(task))),
            ("checkpoint round trip", lambda: method_checkpoint_roundtrip(name, task))]


def suite_checks(name: str) -> list[tuple[str, Callable[[], object]]]:
    SUITES.get(name)
    return [("spec and budgets", lambda: suite_spec(name)),
            ("resets and chunk steps", lambda: suite_env_contract(name)),
            ("smoke trial", lambda: suite_smoke(name))]


def run_checks(checks: list[tuple[str, Callable[[], object]]], log: Callable[[str], None] = print) -> int:
    """Run each check, log `ok` or `FAILED: why` per check; -> the number that failed."""
    failed = 0
    for label, check in checks:
        try:
            check()
            log(f"  ok      {label}")
        except CheckFailed as exc:
            failed += 1
            log(f"  FAILED  {label}: {exc}")
        except Exception as exc:  # a crash inside the user's code is a failed check too, said in one line
            failed += 1
            log(f"  FAILED  {label}: raised {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
    return failed
