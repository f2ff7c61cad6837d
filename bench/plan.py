"""`bench run --dry-run`: what a sweep will do before it does it. Per trial: iterations, env steps per
iteration, evaluation points, and a wall-time estimate from speeds measured by earlier sweeps."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from bench.trial import TrialSpec, next_eval_after, trial_config

REPO = Path(__file__).resolve().parent.parent


def schedule(env_steps: int, per_iteration: int, eval_every: int) -> tuple[int, int]:
    """-> (iterations, evaluation points incl. env step 0) of a trial whose iterations each collect
    `per_iteration` env steps (the last one shortened to the budget), evaluated after the iteration
    that crosses each multiple of eval_every and at the end."""
    iterations = max(1, math.ceil(env_steps / per_iteration))
    points, steps, next_eval = 1, 0, eval_every
    for _ in range(iterations):
        steps = min(steps + per_iteration, env_steps)
        if steps >= next_eval or steps >= env_steps:
            points += 1
            next_eval = next_eval_after(steps, next_eval, eval_every)
    return iterations, points


def trial_plan(spec: TrialSpec) -> dict[str, Any]:
    """One trial's plan. Group methods' iterations are a lower bound (episodes that end before the
    time limit leave more iterations)."""
    suite, method_cls, budget, cfg, _ = trial_config(spec)
    env_spec = suite.spec(spec.task)
    per_iteration = method_cls.env_steps_per_iteration(cfg, env_spec)
    iterations, points = schedule(budget.env_steps, per_iteration, budget.eval_every)
    return {"suite": spec.suite, "task": spec.task, "method": spec.method, "seed": spec.seed,
            "budget": spec.budget, "iterations": iterations,
            "iterations_are_lower_bound": method_cls.needs_group_resets,
            "env_steps_per_iteration": per_iteration, "env_steps": budget.env_steps, "eval_every": budget.eval_every,
            "eval_points": points, "eval_episodes": budget.eval_episodes}


def measured_speeds(dirs: list[Path]) -> dict[tuple[str, str], float]:
    """(suite, method) -> median env steps per wall second of finished trials (training, evaluations
    and cached-or-not pretraining included) in the given results directories."""
    import numpy as np
    import pandas as pd

    from bench import results as res

    rates: dict[tuple[str, str], list[float]] = {}
    for d in dirs:
        try:  # any schema version: only these columns are read
            df = pd.read_parquet(Path(d) / res.RESULTS_FILE, columns=["suite", "method", "trial_id", "status",
                                                                      "eval_index", "env_steps", "wall_s"])
        except Exception:  # missing or unreadable: no speeds from it
            continue
        ok = df[df["status"] == "ok"]
        for (suite, method), g in ok.groupby(["suite", "method"]):
            last = g.sort_values("eval_index").groupby("trial_id").tail(1)
            rates.setdefault((suite, method), []).extend(
                float(r.env_steps) / float(r.wall_s) for r in last.itertuples() if r.wall_s > 0)
    return {k: float(np.median(v)) for k, v in rates.items() if v}


def plan(grid: list[TrialSpec], results_dir: Path, workers: int) -> dict[str, Any]:
    """The whole sweep: per-trial plans with estimated seconds, and the total wall time on `workers`."""
    refs = sorted((REPO / "results").glob("reference-*")) if (REPO / "results").is_dir() else []
    speeds = measured_speeds([Path(results_dir), *refs])
    trials, total, unknown = [], 0.0, 0
    for spec in grid:
        p = trial_plan(spec)
        rate = speeds.get((spec.suite, spec.method))
        p["estimated_s"] = None if rate is None else round(p["env_steps"] / rate, 1)
        total += p["estimated_s"] or 0.0
        unknown += rate is None
        trials.append(p)
    return {"trials": trials, "workers": workers, "estimated_wall_s": round(total / max(workers, 1), 1),
            "trials_without_speed": unknown}


def format_plan(out: dict[str, Any]) -> str:
    lines = [f"{'trial':44s} {'iterations':>10s} {'steps/iter':>10s} {'env steps':>10s} {'evals':>5s} {'est. s':>7s}"]
    for p in out["trials"]:
        label = f"{p['suite']}/{p['task']}/{p['method']}/seed{p['seed']}"
        its = ("≥" if p["iterations_are_lower_bound"] else "") + str(p["iterations"])
        est = "?" if p["estimated_s"] is None else f"{p['estimated_s']:.0f}"
        lines.append(f"{label:44s} {its:>10s} {p['env_steps_per_iteration']:>10,} {p['env_steps']:>10,} "
                     f"{p['eval_points']:>5d} {est:>7s}")
    tail = (f"{len(out['trials'])} trials; estimated wall time {out['estimated_wall_s']:,.0f} s "
            f"on {out['workers']} workers")
    if out["trials_without_speed"]:
        tail += f" ({out['trials_without_speed']} trials without a measured speed are not counted)"
    return "\n".join(lines + [tail, "dry run: nothing was run or written"])


def to_json(out: dict[str, Any]) -> str:
    return json.dumps(out, indent=2)
