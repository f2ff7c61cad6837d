"""`bench run --dry-run`: what a sweep will do before it does it. Per trial: iterations, env steps per
iteration, evaluation points, and a wall-time estimate from speeds measured by earlier sweeps."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.overrides import resolve_trial, variant_label
from bench.trial import TrialSpec

REPO = Path(__file__).resolve().parent.parent


def schedule(env_steps: int, per_iteration: int, eval_every: int) -> tuple[int, int]:
    """-> (iterations, evaluation points incl. env step 0) of a trial whose iterations each collect
    `per_iteration` env steps (the last one shortened to the budget), evaluated after the iteration
    that crosses each multiple of eval_every and at the end. Closed form (a budget of 10^10 env steps answers at
    once): iteration k evaluates when its cumulative steps cross a multiple of eval_every; with M multiples
    within the budget, the iterations crossing them are ceil(m eval_every / per_iteration), all distinct when
    eval_every >= per_iteration, every iteration up to the M-th crossing otherwise (an iteration spans more
    than eval_every steps); the last iteration evaluates too."""
    iterations = max(1, math.ceil(env_steps / per_iteration))
    multiples = env_steps // eval_every
    last = -(-multiples * eval_every // per_iteration)  # the iteration that crosses the last multiple
    crossings = multiples if eval_every >= per_iteration else last
    return iterations, 1 + crossings + (0 if multiples and last == iterations else 1)


def trial_plan(spec: TrialSpec) -> dict[str, Any]:
    """One trial's plan. Group methods' iterations are a lower bound (episodes that end before the
    time limit leave more iterations)."""
    p = resolve_trial(spec)
    method_cls, budget = p.method_cls, p.budget
    per_iteration = method_cls.env_steps_per_iteration(p.cfg, p.env_spec)  # the trial's chunk settings
    iterations, points = schedule(budget.env_steps, per_iteration, budget.eval_every)
    return {"suite": spec.suite, "task": spec.task, "method": spec.method, "variant": variant_label(spec),
            "seed": spec.seed, "budget": spec.budget, "iterations": iterations,
            "iterations_are_lower_bound": method_cls.needs_group_resets,
            "env_steps_per_iteration": per_iteration, "env_steps": budget.env_steps, "eval_every": budget.eval_every,
            "eval_points": points, "eval_episodes": budget.eval_episodes,
            "final_eval_episodes": budget.last_eval_episodes,
            "demo_episodes": demo_count(p),
            **({"demos": p.settings.pretrain.demos} if p.settings.pretrain.demos else {}),
            "bc_steps": None if p.from_scratch else p.bc_steps,
            **({"shared_start": True} if p.settings.pretrain.shared_start and not p.from_scratch else {})}


def demo_count(p) -> int | None:
    """The demonstration episodes a trial's behaviour cloning trains on: the budget's, or all of a named
    file's (None from scratch)."""
    if p.from_scratch:
        return None
    if not p.settings.pretrain.demos:
        return p.budget.demo_episodes
    from bench.pretrain import check_demo_file

    return check_demo_file(p.suite, p.spec.task, p.settings.pretrain)


@dataclass
class MeasuredCosts:
    """From finished trials: (suite, method, budget) and (suite, method) -> median env steps per wall
    second of a trial without the pretraining it built (training and evaluations included; the budget's
    own where measured, since evaluation and start-up weigh more in a small budget); (suite, family) ->
    median seconds per behaviour-cloning step of a shared pretrained policy's build (a build's time
    grows with its recipe length)."""

    speeds: dict[tuple[str, ...], float] = field(default_factory=dict)
    pretrain_step_s: dict[tuple[str, str], float] = field(default_factory=dict)

    def build_s(self, suite: str, family: str, bc_steps: int) -> float | None:
        """Estimated seconds to build a policy of `bc_steps` BC steps (None: none measured)."""
        per_step = self.pretrain_step_s.get((suite, family))
        return None if per_step is None else round(per_step * bc_steps, 1)


def measured_costs(dirs: list[Path]) -> MeasuredCosts:
    import numpy as np

    from bench import results as res
    from bench.registry import METHODS

    rates: dict[tuple[str, str], list[float]] = {}
    builds: dict[tuple[str, str], list[float]] = {}
    for d in dirs:
        try:  # any schema version: only these columns are read
            df = res.load(Path(d))[["suite", "method", "budget", "trial_id", "status", "eval_index", "env_steps",
                                    "wall_s", "pretrain_s", "meta"]]
        except Exception:  # missing or unreadable: no costs from it
            continue
        ok = df[df["status"] == "ok"]
        last = ok.sort_values("eval_index").groupby("trial_id").tail(1)
        for r in last.itertuples():
            built = float(r.pretrain_s) if r.pretrain_s == r.pretrain_s else 0.0  # NaN: not recorded
            if r.wall_s - built > 0:  # by budget too: a smaller budget's fixed costs weigh more per env step
                for key in ((r.suite, r.method), (r.suite, r.method, r.budget)):
                    rates.setdefault(key, []).append(float(r.env_steps) / (r.wall_s - built))
            steps = _bc_steps(r.meta) if built > 0 and r.method in METHODS.names() else 0
            if steps:
                builds.setdefault((r.suite, METHODS.get(r.method).policy_family), []).append(built / steps)
    return MeasuredCosts({k: float(np.median(v)) for k, v in rates.items()},
                         {k: float(np.median(v)) for k, v in builds.items()})


def _bc_steps(meta: str) -> int:
    """The BC steps a row's pretrained policy ran (0: not recorded)."""
    try:
        return int(json.loads(meta).get("pretrain", {}).get("bc_steps") or 0)
    except (TypeError, ValueError, AttributeError):
        return 0


def pending_pretraining(grid: list[TrialSpec], costs: MeasuredCosts) -> list[dict[str, Any]]:
    """The shared pretrained policies the grid needs that are not in the cache yet, each with its
    estimated build seconds (None when none was measured for its suite and family)."""
    from bench.pretrain import pretrained_entry

    out, seen = [], set()
    for spec in grid:
        p = resolve_trial(spec)
        if p.from_scratch:
            continue
        args = p.pretrain_args()
        suite, family = args[0], args[3]
        key, path = pretrained_entry(*args)
        if key in seen or path.exists():
            continue
        seen.add(key)
        out.append({"suite": spec.suite, "task": spec.task, "seed": spec.seed, "family": family, "cache_key": key,
                    "demo_episodes": demo_count(p), "bc_steps": args[5], "path": str(path),
                    "estimated_s": costs.build_s(suite.name, family, args[5])})
    return out


def plan(grid: list[TrialSpec], results_dir: Path, workers: int) -> dict[str, Any]:
    """The whole sweep: per-trial plans with estimated seconds, the pretrained policies still to build,
    and the total wall time on `workers` (trials plus builds, spread over the workers)."""
    refs = sorted((REPO / "results").glob("reference-*")) if (REPO / "results").is_dir() else []
    costs = measured_costs([Path(results_dir), *refs])
    trials, total, unknown = [], 0.0, 0
    for spec in grid:
        p = trial_plan(spec)
        rate = costs.speeds.get((spec.suite, spec.method, spec.budget), costs.speeds.get((spec.suite, spec.method)))
        p["estimated_s"] = None if rate is None else round(p["env_steps"] / rate, 1)
        total += p["estimated_s"] or 0.0
        unknown += rate is None
        trials.append(p)
    builds = pending_pretraining(grid, costs)
    total += sum(b["estimated_s"] or 0.0 for b in builds)
    return {"trials": trials, "pretraining": builds, "workers": workers,
            "estimated_wall_s": round(total / max(workers, 1), 1), "trials_without_speed": unknown,
            "pretraining_without_estimate": sum(b["estimated_s"] is None for b in builds)}


def format_plan(out: dict[str, Any]) -> str:
    labels = [f"{p['suite']}/{p['task']}/{p['method']}{f'[{v}]' if (v := p['variant']) else ''}/seed{p['seed']}"
              for p in out["trials"]]
    w = max([44, *map(len, labels)])
    lines = [f"{'trial':{w}s} {'iterations':>10s} {'steps/iter':>10s} {'env steps':>10s} {'evals':>5s} {'est. s':>7s}"]
    for p, label in zip(out["trials"], labels):
        its = ("≥" if p["iterations_are_lower_bound"] else "") + str(p["iterations"])
        est = "?" if p["estimated_s"] is None else f"{p['estimated_s']:.0f}"
        lines.append(f"{label:{w}s} {its:>10s} {p['env_steps_per_iteration']:>10,} {p['env_steps']:>10,} "
                     f"{p['eval_points']:>5d} {est:>7s}")
    tail = (f"{len(out['trials'])} trials; estimated wall time {out['estimated_wall_s']:,.0f} s "
            f"on {out['workers']} workers")
    if out["pretraining"]:
        tail += f", including {len(out['pretraining'])} shared pretrained policies to build"
    if out["trials_without_speed"]:
        tail += f" ({out['trials_without_speed']} trials without a measured speed are not counted)"
    if out["pretraining_without_estimate"]:
        tail += f" ({out['pretraining_without_estimate']} pretraining builds without a measured time are not counted)"
    return "\n".join(lines + [tail, "dry run: nothing was run or written"])


def to_json(out: dict[str, Any]) -> str:
    return json.dumps(out, indent=2)
