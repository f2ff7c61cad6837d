"""`bench perf`: throughput benchmark (not a test). Every ratio is measured in the same run as its
baseline: the suite's raw vector-env speed with random actions is the ceiling each method's
fine-tuning throughput is divided by. Each method runs in a fresh subprocess so its peak memory is
its own."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from typing import Any

import numpy as np
import torch

from bench import timing
from bench.trial import TrialSpec, build_method


def env_ceiling(suite, task: str, n_envs: int, seconds: float = 2.0, seed: int = 0, windows: int = 3) -> float:
    """Env steps/s of `n_envs` envs stepping uniformly random action chunks (in-process): the best of
    `windows` windows of `seconds` each (a ceiling; single windows vary by ~20% on a busy machine)."""
    env_spec = suite.spec(task)
    env = suite.make_env(task, n_envs, seed)
    rng = np.random.default_rng(seed)
    env.reset()
    rates = []
    for _ in range(windows):
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            res = env.step_chunk(rng.uniform(-1, 1, size=(n_envs, env_spec.act_steps, env_spec.act_dim)))
            steps += int(res.steps.sum())
        rates.append(steps / (time.perf_counter() - t0))
    env.close()
    return max(rates)


def method_throughput(spec: TrialSpec, iterations: int = 2, warmup: int = 1) -> dict[str, Any]:
    """Fine-tuning throughput of one method after `warmup` iterations: env steps/s, wall-clock split
    by phase, NFE per env step, peak RSS of this process. Steady state: with warmup > 0 the method's
    critic-only warm-up iterations (critic_warmup_iters, e.g. DPPO's manipulation preset) and an
    off-policy method's replay warm-up (learning_starts) are warm-up too, so every measured iteration
    updates the policy."""
    torch.set_num_threads(spec.threads)
    method, ctx = build_method(spec)
    if warmup:
        warmup = max(warmup, 1 + getattr(method.cfg, "critic_warmup_iters", 0))
    for _ in range(warmup):
        method.train_iteration()
    while getattr(method, "warming_up", lambda: False)():  # off-policy: until its updates run
        method.train_iteration()
    chunks = _count_chunk_steps(ctx.env)
    steps0, nfe0, before, t0 = ctx.counters.env_steps, ctx.policy.nfe, timing.snapshot(), time.perf_counter()
    for _ in range(iterations):
        method.train_iteration()
    wall = time.perf_counter() - t0
    split = timing.since(before)
    steps, nfe = ctx.counters.env_steps - steps0, ctx.policy.nfe - nfe0
    split["update"] = wall - sum(split.get(k, 0.0) for k in ("env", "sample", "value"))
    ctx.env.close()
    return {"suite": spec.suite, "task": spec.task, "method": spec.method, "budget": spec.budget,
            "iterations": iterations, "env_steps": steps, "wall_s": wall, "env_steps_per_s": steps / wall,
            "chunk_steps": chunks[0] * ctx.env.num_envs, "act_steps": ctx.policy_spec.act_steps,
            "split_s": {k: split.get(k, 0.0) for k in timing.PHASES}, "nfe_per_env_step": nfe / max(steps, 1),
            "peak_rss_mb": peak_rss_mb(), "threads": torch.get_num_threads()}


def _count_chunk_steps(env) -> list[int]:
    """Counts the training env's vector chunk steps from now on (in the returned list's one cell): an
    iteration of n_steps chunk steps on n_envs envs plans n_envs x n_steps x act_steps env steps, as the
    references count them, though an episode that ends inside a chunk executes fewer."""
    count, step = [0], env.step_chunk

    def counted(actions, *active):  # `active` where the env takes it (ChunkVecEnv.partial_steps)
        count[0] += 1
        return step(actions, *active)

    env.step_chunk = counted
    return count


def trial_split(spec: TrialSpec) -> dict[str, Any]:
    """One whole trial, as `bench run` runs it (evaluations and their schedule included), in this process:
    its wall time split into the shared policy's build, training (env stepping, policy sampling, value /
    log-prob passes, updates and the rest) and evaluation (its env stepping and sampling)."""
    from bench.trial import run_trial

    torch.set_num_threads(spec.threads)
    before, t0 = timing.snapshot(), time.perf_counter()
    res = run_trial(spec)
    wall = time.perf_counter() - t0
    if res.status != "ok":
        return {"trial": spec.label, "budget": spec.budget, "error": res.error.splitlines()[0]}
    got = timing.since(before)
    build = res.records[0]["pretrain_s"]
    evaluation = got.get("eval", 0.0)
    train = {k: got.get(k, 0.0) for k in ("env", "sample", "value")}
    train["update"] = wall - build - evaluation - sum(train.values())  # updates and the rest of the loop
    last = res.records[-1]
    return {"trial": spec.label, "budget": spec.budget, "env_steps": last["env_steps"], "wall_s": wall,
            "build_s": build, "train_s": train, "eval_s": evaluation,
            "eval_split_s": {k: got.get(f"eval/{k}", 0.0) for k in ("env", "sample")},
            "eval_points": len(res.records), "eval_episodes": sum(r["eval_episodes"] for r in res.records),
            "final_score": last["normalized_score"], "peak_rss_mb": peak_rss_mb(), "threads": torch.get_num_threads()}


def format_trial(r: dict[str, Any]) -> str:
    if "error" in r:
        return f"{r['trial']} ({r['budget']}): failed: {r['error']}"
    t, e = r["train_s"], r["eval_split_s"]
    return (f"{r['trial']} ({r['budget']}): {r['env_steps']:,} env steps in {r['wall_s']:,.0f} s "
            f"({r['wall_s'] / 60:.1f} min): training {sum(t.values()):,.0f} s (env {t['env']:,.0f}, sampling "
            f"{t['sample']:,.0f}, value {t['value']:,.0f}, updates and the rest {t['update']:,.0f}), evaluation "
            f"{r['eval_s']:,.0f} s ({r['eval_points']} points, {r['eval_episodes']:,} episodes; env {e['env']:,.0f}, "
            f"sampling {e['sample']:,.0f}), shared policy's build {r['build_s']:,.0f} s (0 when cached); "
            f"peak RSS {r['peak_rss_mb']:,.0f} MB")


def peak_rss_mb() -> float:
    """This process's peak resident memory. VmHWM belongs to the address space, which exec replaces;
    ru_maxrss survives fork + exec, so in a fresh subprocess it would report the parent's peak."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _in_subprocess(spec: TrialSpec, iterations: int, whole_trial: bool = False) -> dict[str, Any]:
    args = json.dumps({"spec": spec.__dict__, "iterations": iterations, "trial": whole_trial})
    out = subprocess.run([sys.executable, "-m", "bench.perf", args], capture_output=True, text=True,
                         env={**os.environ, "OMP_NUM_THREADS": str(spec.threads)})
    if out.returncode != 0:
        return {"method": spec.method, "task": spec.task, "error": out.stderr.strip().splitlines()[-1:]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_trials(suite_name: str, tasks: list[str], methods: list[str], budget: str, overrides: tuple = (),
               log=print, threads: int = 1) -> dict[str, Any]:
    """`bench perf --trial`: one whole trial (seed 0) per task and method, each in a fresh process with
    `threads` torch threads."""
    from bench.numerics import machine_line

    out: dict[str, Any] = {"machine": machine_line(threads), "suite": suite_name, "budget": budget, "threads": threads,
                           "trials": []}
    log(out["machine"])
    for task in tasks:
        for m in methods:
            row = _in_subprocess(TrialSpec(suite_name, task, m, 0, budget, overrides, threads), 0, whole_trial=True)
            row.setdefault("trial", f"{suite_name}/{task}/{m}/seed0")
            row.setdefault("budget", budget)
            out["trials"].append(row)
            log(format_trial(row))
    return out


def run_perf(suite_name: str, tasks: list[str], methods: list[str], budget: str = "quick", iterations: int = 2,
             overrides: tuple = (), log=print, threads: int = 1) -> dict[str, Any]:
    from bench.numerics import machine_line
    from bench.overrides import trial_config
    from bench.registry import SUITES

    suite = SUITES.get(suite_name)()
    out: dict[str, Any] = {"machine": machine_line(threads), "suite": suite_name, "budget": budget,
                           "threads": threads, "ceilings": {}, "methods": []}
    log(out["machine"])
    for task in tasks:
        for name, switch in suite.speedups().items():
            off, on = _with_switch(switch, False, suite, task), _with_switch(switch, True, suite, task)
            out.setdefault("speedups", []).append({"task": task, "speedup": name, "off_env_steps_per_s": off,
                                                   "on_env_steps_per_s": on, "ratio": on / off})
            log(f"{suite_name}/{task}: {name}: env ceiling {off:,.0f} -> {on:,.0f} env steps/s "
                f"({on / off:.2f}x, 16 envs)")
        for m in methods:
            # the ceiling is measured right before each method, with that method's number of envs: this
            # machine's speed drifts by up to ~20% over minutes, so a ratio only holds for adjacent runs
            spec = TrialSpec(suite_name, task, m, 0, budget, overrides, threads)
            _, method_cls, _, cfg, _ = trial_config(spec)
            n_envs = method_cls.n_envs(cfg)
            ceiling = env_ceiling(suite, task, n_envs)
            out["ceilings"].setdefault(task, []).append({"method": m, "n_envs": n_envs, "env_steps_per_s": ceiling})
            log(f"{suite_name}/{task}: raw env ceiling {ceiling:,.0f} env steps/s ({n_envs} envs, random actions)")
            row = _in_subprocess(spec, iterations)
            if "error" not in row:
                row["ceiling_env_steps_per_s"] = ceiling
                row["fraction_of_ceiling"] = row["env_steps_per_s"] / ceiling
            out["methods"].append(row)
            log(format_row(row))
    return out


def _with_switch(switch, enabled: bool, suite, task: str) -> float:
    switch(enabled)
    try:
        return env_ceiling(suite, task, 16)
    finally:
        switch(True)


def format_row(r: dict[str, Any]) -> str:
    if "error" in r:
        return f"  {r['method']:14s} FAILED: {r['error']}"
    s = r["split_s"]
    tot = max(sum(s.values()), 1e-9)
    parts = " ".join(f"{k} {100 * v / tot:4.1f}%" for k, v in s.items())
    return (f"  {r['method']:14s} {r['env_steps_per_s']:9,.0f} env steps/s = {100 * r['fraction_of_ceiling']:5.1f}% "
            f"of ceiling | {parts} | NFE/env step {r['nfe_per_env_step']:6.1f} | peak {r['peak_rss_mb']:6.0f} MB")


if __name__ == "__main__":  # one measurement in a fresh process: python -m bench.perf '<json>'
    req = json.loads(sys.argv[1])
    d = req["spec"]
    d["overrides"] = tuple(tuple(x) for x in d["overrides"])
    spec = TrialSpec(**d)
    print(json.dumps(trial_split(spec) if req.get("trial") else method_throughput(spec, req["iterations"])))
