"""From the results table to score matrices, curves and every number `bench report` shows.

Rules (written into the report):
- A trial's score is the normalized score of its *final* evaluation (the last eval_index), never best-so-far.
- Trials are compared within a (suite, budget) group. A trial given settings (`--set`, `--sweep`) is a variant,
  its own row, named by the method and those settings (`grpo[actor_lr=1e-05]`). If the same (suite, budget, task,
  method, variant, seed) appears under several config hashes (the code's defaults changed between them), the
  last finished trial is used and the others are listed as superseded.
- A method's score matrix needs the same runs on every task: it uses the seeds that finished on *every* task of
  the group. Runs of other seeds are listed as dropped; a method with no score on some task is left out of the
  aggregates (listed, with the reason). The per-task table uses every finished seed of its cell.
- Curves: each run's curve (normalized score at its evaluation points against env steps, wall-clock seconds, or
  `nfe`) is interpolated piecewise-linearly onto GRID_POINTS points evenly spaced from the smallest first x to the
  largest last x among the method's runs; a run holds its final score after its last evaluation (its budget is
  spent). Wall-clock seconds count from each run's first evaluation (the pretrained policy), so setup and
  pretraining time, which the pretraining cache makes uneven, is left out. Evaluation points without a score
  are skipped.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from bench import comparisons, stats
from bench.results import method_labels

AXES = {"env_steps": "env steps", "wall_s": "wall-clock seconds after the first evaluation",
        "nfe": "NFE (training forward passes per sample)"}
GRID_POINTS = 32
TAU_POINTS = 101
UNRANKED = "-"
MIN_CLAIM_SEEDS = 5  # fewer seeds per task: the report flags the claim (rliable's practice: >= 5 runs)


@dataclass
class Group:
    """The runs of one (suite, budget): matrices (R_m, T) of the methods in the aggregates, and what was left out."""

    suite: str
    budget: str
    tasks: list[str]
    methods: list[str]
    matrices: dict[str, np.ndarray] = field(default_factory=dict)
    seeds: dict[str, list[int]] = field(default_factory=dict)
    excluded: list[dict] = field(default_factory=list)
    dropped: list[dict] = field(default_factory=list)
    missing: list[dict] = field(default_factory=list)

    @property
    def label(self) -> str:
        return f"{self.suite} / {self.budget}"


Interval = tuple[float, float, float]  # (estimate, low, high) at stats.LEVEL


@dataclass
class GroupResult:
    """Everything the report shows for one Group; every interval is an Interval.

    aggregates: {method: {"iqm" | "mean" | "median" | "optimality_gap": Interval}} of the final scores;
    pretrained, improvement: {method: {"iqm": Interval}} of the step-0 scores and of final - step 0;
    poi: {(method, versus): Interval} of P(method > versus); taus (K,) and profiles {method: (point, low,
    high), each (K,)}: the performance profiles; efficiency: {(axis, method): (grid (G,), point, low, high)}
    IQM curves on each of AXES; per_task: one row per (task, method) with score, start and improvement and
    their intervals, compute and samplers (own_score: the final score under the method's own sampler);
    task_curves: {(task, method): (grid, point, low, high, runs)}; ranks: {method: rank as printed};
    compute: {method: mean env steps, optimizer steps, NFE, wall seconds per ranked run, and
    "eval_sampler"}; pairs: the paired verdicts (comparisons.Pair) of the tested methods; power: their power
    line (comparisons.power_line); collapsed: {method: fraction of its runs that fell} for the methods that did
    not learn here."""

    group: Group
    aggregates: dict[str, dict[str, Interval]]
    pretrained: dict[str, dict[str, Interval]]
    improvement: dict[str, dict[str, Interval]]
    poi: dict[tuple[str, str], Interval]
    taus: np.ndarray
    profiles: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
    efficiency: dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
    per_task: pd.DataFrame
    task_curves: dict[tuple[str, str], tuple]
    ranks: dict[str, str]
    compute: dict[str, dict]
    pairs: list[comparisons.Pair] = field(default_factory=list)
    power: dict = field(default_factory=dict)
    collapsed: dict[str, float] = field(default_factory=dict)


@dataclass
class Analysis:
    """`analyze`'s result: the groups (the all-suites group first) and the superseded trials."""

    groups: list[GroupResult]
    superseded: pd.DataFrame
    basis: str = "common"  # the evaluation sampler every score is under (on_basis)
    margin: float = comparisons.MARGIN  # the equivalence margin of the paired verdicts, in points


def final_rows(df: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """-> (one row per ok trial with its last evaluation, superseded trials)."""
    ok = df[(df["status"] == "ok") & (df["eval_index"] >= 0)]
    last = ok.sort_values(["trial_id", "eval_index"], kind="stable").groupby("trial_id", sort=True).tail(1)
    cell = ["suite", "budget", "task", "method", "seed"]
    last = last.sort_values(cell + ["finished_at", "trial_id"], kind="stable")
    dup = last.duplicated(cell, keep="last")
    superseded = last.loc[dup, cell + ["config_hash", "finished_at"]].reset_index(drop=True)
    return last[~dup].reset_index(drop=True), superseded


def build_groups(df: pd.DataFrame, final: pd.DataFrame) -> list[Group]:
    groups = []
    for (suite, budget), g in df.groupby(["suite", "budget"], sort=True):
        tasks, methods = sorted(g["task"].unique()), sorted(g["method"].unique())
        grp = Group(suite, budget, tasks, methods)
        f = final[(final["suite"] == suite) & (final["budget"] == budget)]
        scored = f[f["normalized_score"].notna()]
        failed = g[g["status"] != "ok"]
        expected = sorted(int(s) for s in g["seed"].unique())
        by_cell = {k: v for k, v in scored.groupby(["task", "method"], sort=True)}
        for task in tasks:
            for method in methods:
                have = set(by_cell[(task, method)]["seed"].astype(int)) if (task, method) in by_cell else set()
                lack = [s for s in expected if s not in have]
                if not lack:
                    continue
                fail = set(failed[(failed["task"] == task) & (failed["method"] == method)]["seed"].astype(int))
                noscore = set(f[(f["task"] == task) & (f["method"] == method)]["seed"].astype(int)) - have
                why = ["failed" if s in fail else "finished without a score" if s in noscore else "not run"
                       for s in lack]
                grp.missing.append({"suite": suite, "budget": budget, "task": task, "method": method,
                                    "seeds": len(have), "expected": len(expected),
                                    "missing_seeds": " ".join(map(str, lack)),
                                    "reason": ", ".join(f"{s}: {w}" for s, w in zip(lack, why))})
        for method in methods:
            per_task = {t: by_cell[(t, method)] for t in tasks if (t, method) in by_cell}
            if len(per_task) < len(tasks):
                gone = [t for t in tasks if t not in per_task]
                grp.excluded.append({"method": method, "reason": f"no finished run on task(s) {', '.join(gone)}"})
                continue
            common = sorted(set.intersection(*(set(v["seed"].astype(int)) for v in per_task.values())))
            for t, v in per_task.items():
                for s in sorted(set(v["seed"].astype(int)) - set(common)):
                    grp.dropped.append({"task": t, "method": method, "seed": s,
                                        "reason": "this seed did not finish on every task of the group"})
            if not common:
                grp.excluded.append({"method": method, "reason": "no seed finished on every task"})
                continue
            mat = np.empty((len(common), len(tasks)))
            for j, t in enumerate(tasks):
                v = per_task[t].set_index("seed")["normalized_score"]
                mat[:, j] = v.loc[common].to_numpy(dtype=np.float64)
            grp.matrices[method], grp.seeds[method] = mat, common
        groups.append(grp)
    return groups


def run_curves(df: pd.DataFrame, final: pd.DataFrame) -> dict[str, dict[str, np.ndarray]]:
    """-> {trial_id: {"score": (P,), "env_steps": (P,), "wall_s": (P,), "nfe": (P,)}} for the trials in `final`."""
    rows = df[df["trial_id"].isin(set(final["trial_id"])) & df["normalized_score"].notna()]
    rows = rows.sort_values(["trial_id", "eval_index"], kind="stable")
    ids = rows["trial_id"].to_numpy()
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]]) if len(ids) else np.array([], dtype=int)
    bounds = list(zip(starts, list(starts[1:]) + [len(ids)]))
    cols = {c: rows[c].to_numpy(dtype=np.float64) for c in ["normalized_score", *AXES]}
    out = {}
    for a, b in bounds:
        c = {"score": cols["normalized_score"][a:b], **{ax: cols[ax][a:b] for ax in AXES}}
        c["wall_s"] = c["wall_s"] - c["wall_s"][0]
        out[ids[a]] = c
    return out


def _curve_matrix(runs: list[list[dict]], axis: str) -> tuple[np.ndarray, np.ndarray]:
    """runs[r][t] = a run's curve -> (grid (G,), scores (G, R, T)) on the common grid."""
    flat = [c for row in runs for c in row]
    grid = stats.common_grid([c[axis] for c in flat], GRID_POINTS)
    out = np.empty((len(grid), len(runs), len(runs[0])))
    for r, row in enumerate(runs):
        for t, c in enumerate(row):
            out[:, r, t] = stats.interpolate(c[axis], c["score"], grid)
    return grid, out


ALL_SUITES = "all suites"


def with_overall(df: pd.DataFrame) -> pd.DataFrame:
    """With more than one suite at a budget, the table plus a copy of those rows as one more group,
    suite ALL_SUITES, tasks named suite/task: the overall view across suites (normalized scores)."""
    parts = [df]
    for _, g in df.groupby("budget", sort=True):
        if g["suite"].nunique() > 1:
            g = g.copy()
            g["task"] = g["suite"] + "/" + g["task"]
            g["trial_id"] = ALL_SUITES + "/" + g["trial_id"]
            g["suite"] = ALL_SUITES
            parts.append(g)
    return pd.concat(parts, ignore_index=True) if len(parts) > 1 else df


def samplers(rows: pd.DataFrame) -> str:
    """The evaluation sampler(s) the rows' trials were scored with (a method's own, e.g. "ode"), joined."""
    return ", ".join(sorted(rows["eval_sampler"].dropna().astype(str).unique())) or "?"


def merge_samplers(joined: Iterable[str]) -> str:
    """Strings as `samplers` returns them (e.g. ["ddpm, ode", "ode"]) -> each sampler once, joined ("ddpm, ode")."""
    return ", ".join(sorted({s for j in joined for s in j.split(", ") if s != "?"})) or "?"


SCORE_BASES = ("common", "own")


def on_basis(df: pd.DataFrame, basis: str) -> pd.DataFrame:
    """The table scored under `basis`: "own" keeps each method's own evaluation sampler; "common" puts
    its family's common sampler's score, success rate, return and name (the common_* columns) in
    normalized_score, success_rate, return_mean and eval_sampler, where a row records them (a table
    written before them keeps its own). The own score stays in own_score, its sampler in own_sampler."""
    if basis not in SCORE_BASES:
        raise ValueError(f"score basis {basis!r}; accepted: {', '.join(SCORE_BASES)}")
    df = df.assign(own_score=df["normalized_score"], own_sampler=df["eval_sampler"])
    if basis == "common" and "common_score" in df:
        has = df["common_score"].notna()
        for own, common in (("normalized_score", "common_score"), ("success_rate", "common_success_rate"),
                            ("return_mean", "common_return_mean"), ("eval_sampler", "common_sampler")):
            df[own] = df[own].where(~has, df[common])
    return df


def analyze(df: pd.DataFrame, reps: int, seed: int, basis: str = "common",
            margin: float = comparisons.MARGIN) -> Analysis:
    """Everything the report shows, as plain tables and arrays, scored under `basis` (`on_basis`); "similar"
    verdicts within ±margin points."""
    df = with_overall(on_basis(df, basis))
    df = df.assign(method=method_labels(df))  # a trial given other settings is its own row (a variant)
    final, superseded = final_rows(df)
    groups = build_groups(df, final)
    curves = run_curves(df, final)
    tid = {(r.suite, r.budget, r.task, r.method, int(r.seed)): r.trial_id
           for r in final[["suite", "budget", "task", "method", "seed", "trial_id"]].itertuples(index=False)}
    out = Analysis([], superseded, basis, margin)
    evals = df[(df["status"] == "ok") & (df["eval_index"] >= 0)]
    se_of = dict(zip(zip(evals["trial_id"], evals["eval_index"].astype(int)), comparisons.score_se(evals)))
    final_se = {t: se_of.get((t, int(i)), np.nan) for t, i in zip(final["trial_id"], final["eval_index"])}
    firsts = evals[evals["eval_index"] == 0]
    start_scores = dict(zip(firsts["trial_id"], firsts["normalized_score"].astype(np.float64)))
    for grp in groups:
        lab = (grp.suite, grp.budget)
        agg = stats.interval_estimates(grp.matrices, reps=reps, seed=seed, label=lab)
        starts = {m: np.array([[start_scores[tid[(grp.suite, grp.budget, t, m, s)]] for t in grp.tasks]
                               for s in grp.seeds[m]]) for m in sorted(grp.matrices)}
        start_agg = stats.interval_estimates(starts, ["iqm"], reps, seed, label=(*lab, "pretrained"))
        gain_agg = stats.interval_estimates({m: grp.matrices[m] - starts[m] for m in starts}, ["iqm"], reps, seed,
                                            label=(*lab, "improvement"))
        poi = stats.improvement_matrix(grp.matrices, reps=reps, seed=seed, label=lab)
        cells = {m: [[tid[(grp.suite, grp.budget, t, m, s)] for t in grp.tasks] for s in grp.seeds[m]]
                 for m in grp.matrices}
        fell = {m: comparisons.fell(starts[m], grp.matrices[m], [[se_of.get((i, 0), np.nan) for i in row]
                                                                 for row in cells[m]],
                                    [[final_se[i] for i in row] for row in cells[m]]) for m in cells}
        collapsed = {m: float(f.mean()) for m, f in fell.items() if f.mean() > 0.5}
        tested = {m: x for m, x in grp.matrices.items()
                  if m not in collapsed and len(grp.seeds[m]) >= comparisons.MIN_SEEDS}
        pairs = comparisons.compare(tested, grp.seeds, margin=margin)
        allv = np.concatenate([m.ravel() for m in grp.matrices.values()]) if grp.matrices else np.zeros(1)
        taus = np.linspace(min(0.0, np.floor(allv.min())), max(100.0, np.ceil(allv.max())), TAU_POINTS)
        prof = {m: stats.performance_profile_ci(x, taus, reps, stats.stream_seed(seed, lab, m, "profile"))
                for m, x in sorted(grp.matrices.items())}
        eff = {}
        for axis in AXES:
            for m in sorted(grp.matrices):
                runs = [[curves[tid[(grp.suite, grp.budget, t, m, s)]] for t in grp.tasks] for s in grp.seeds[m]]
                grid, mat = _curve_matrix(runs, axis)
                eff[(axis, m)] = (grid, *stats.curve_ci(mat, stats.iqm, reps,
                                                        stats.stream_seed(seed, lab, m, "curve", axis)))
        per_task, task_curves = [], {}
        fin = final[(final["suite"] == grp.suite) & (final["budget"] == grp.budget) & final["normalized_score"].notna()]
        for (task, method), c in fin.groupby(["task", "method"], sort=True):
            c = c.sort_values("seed")
            x = c["normalized_score"].to_numpy(dtype=np.float64)[:, None]
            p, lo, hi = stats.bootstrap(x, stats.mean, reps, stats.stream_seed(seed, lab, task, method, "task"))
            # the pretrained policy's score (env step 0, the shared checkpoint) and each run's change from it
            x0 = c["trial_id"].map(start_scores).to_numpy(dtype=np.float64)[:, None]
            p0, lo0, hi0 = stats.bootstrap(x0, stats.mean, reps, stats.stream_seed(seed, lab, task, method, "start"))
            pd_, lod, hid = stats.bootstrap(x - x0, stats.mean, reps,
                                            stats.stream_seed(seed, lab, task, method, "improvement"))
            per_task.append({"suite": grp.suite, "budget": grp.budget, "task": task, "method": method,
                             "seeds": len(c), "score": float(p), "ci_low": float(lo), "ci_high": float(hi),
                             "start": float(p0), "start_low": float(lo0), "start_high": float(hi0),
                             "improvement": float(pd_), "improvement_low": float(lod),
                             "improvement_high": float(hid), "grad_steps": float(c["grad_steps"].mean()),
                             "success_rate": float(c["success_rate"].mean()),
                             "return_mean": float(c["return_mean"].mean()),
                             "env_steps": float(c["env_steps"].mean()), "wall_s": float(c["wall_s"].mean()),
                             "nfe": float(c["nfe"].mean()), "eval_sampler": samplers(c),
                             "own_score": float(c["own_score"].mean()),
                             "own_sampler": ", ".join(sorted(c["own_sampler"].dropna().astype(str).unique())) or "?"})
            grid, mat = _curve_matrix([[curves[i]] for i in c["trial_id"]], "env_steps")
            task_curves[(task, method)] = (grid, *stats.curve_ci(
                mat, stats.mean, reps, stats.stream_seed(seed, lab, task, method, "task-curve")), len(c))
        per_task = pd.DataFrame(per_task)
        compute = {m: run_compute(v, grp.seeds.get(m)) | {"eval_sampler": samplers(v)}
                   for m, v in fin.groupby("method", sort=True)}
        out.groups.append(GroupResult(grp, agg, start_agg, gain_agg, poi, taus, prof, eff, per_task, task_curves,
                                      _ranks(agg, sorted(tested), pairs), compute, pairs,
                                      comparisons.power_line(pairs, len(grp.tasks)), collapsed))
    out.groups.sort(key=lambda r: (r.group.suite != ALL_SUITES, r.group.suite, r.group.budget))
    return out


def run_compute(rows: pd.DataFrame, seeds: list[int] | None) -> dict[str, float]:
    """Mean env steps, optimizer steps, NFE and wall seconds per run: over one method's final rows (R,), the
    mean of each task's mean. With `seeds` (the method's aggregated seeds) only those runs count, so the
    compute printed beside a rank is that of the runs ranked."""
    if seeds is not None:
        rows = rows[rows["seed"].astype(int).isin(seeds)]
    tasks = [v.sort_values("seed") for _, v in rows.groupby("task", sort=True)]
    return {k: float(pd.Series([float(v[k].mean()) for v in tasks], dtype=np.float64).mean())
            for k in ("env_steps", "grad_steps", "nfe", "wall_s")}


def _ranks(agg: dict, tested: list[str], pairs: list[comparisons.Pair]) -> dict[str, str]:
    """Ranks by the paired verdicts (comparisons.ranks) among the tested methods; '-' for the others (one run
    per task, or did not learn here)."""
    out = comparisons.ranks(tested, pairs)
    return {m: out.get(m, UNRANKED) for m in sorted(agg)}


def long_rows(result: Analysis) -> list[dict]:
    """Every number with its interval, one row each (the aggregates.csv / aggregates.json rows)."""
    rows = []

    def add(g, section, metric, est, lo, hi, method="", versus="", task="", x=None, n_runs=None, n_tasks=None):
        rows.append({"section": section, "suite": g.suite, "budget": g.budget, "method": method, "versus": versus,
                     "task": task, "metric": metric, "x": x, "estimate": float(est), "ci_low": float(lo),
                     "ci_high": float(hi), "n_runs": n_runs, "n_tasks": n_tasks})

    for r in result.groups:
        g = r.group
        for m, metrics in r.aggregates.items():
            for name, (p, lo, hi) in metrics.items():
                add(g, "aggregate", name, p, lo, hi, m, n_runs=len(g.seeds[m]), n_tasks=len(g.tasks))
            for section in ("pretrained", "improvement"):
                p, lo, hi = getattr(r, section)[m]["iqm"]
                add(g, f"aggregate_{section}", "iqm", p, lo, hi, m, n_runs=len(g.seeds[m]), n_tasks=len(g.tasks))
        for (a, b), (p, lo, hi) in sorted(r.poi.items()):
            add(g, "probability_of_improvement", "P(method > versus)", p, lo, hi, a, b,
                n_runs=len(g.seeds[a]), n_tasks=len(g.tasks))
        for q in r.pairs:
            add(g, "paired_difference", "mean of method - versus over (task, seed) cells", q.mean, q.low, q.high,
                q.method, q.versus, n_runs=q.units, n_tasks=len(g.tasks))
        for m, (p, lo, hi) in r.profiles.items():
            for k, tau in enumerate(r.taus):
                add(g, "performance_profile", "fraction of runs > tau", p[k], lo[k], hi[k], m, x=float(tau),
                    n_runs=len(g.seeds[m]), n_tasks=len(g.tasks))
        for (axis, m), (grid, p, lo, hi) in sorted(r.efficiency.items()):
            for k, xv in enumerate(grid):
                add(g, f"sample_efficiency_{axis}", "iqm", p[k], lo[k], hi[k], m, x=float(xv),
                    n_runs=len(g.seeds[m]), n_tasks=len(g.tasks))
        for row in r.per_task.to_dict("records"):
            add(g, "per_task", "mean", row["score"], row["ci_low"], row["ci_high"], row["method"], task=row["task"],
                n_runs=row["seeds"], n_tasks=1)
            add(g, "per_task_pretrained", "mean", row["start"], row["start_low"], row["start_high"], row["method"],
                task=row["task"], n_runs=row["seeds"], n_tasks=1)
            add(g, "per_task_improvement", "mean of final - pretrained", row["improvement"], row["improvement_low"],
                row["improvement_high"], row["method"], task=row["task"], n_runs=row["seeds"], n_tasks=1)
        for (task, m), (grid, p, lo, hi, n) in sorted(r.task_curves.items()):
            for k, xv in enumerate(grid):
                add(g, "learning_curve_env_steps", "mean", p[k], lo[k], hi[k], m, task=task, x=float(xv),
                    n_runs=n, n_tasks=1)
    return rows
