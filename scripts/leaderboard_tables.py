"""Leaderboard and reference-sweep tables for `docs/results/`, regenerated from results.

The per-task tables of `docs/results/leaderboard.md`, `docs/results/leaderboard-runs.md` and
`docs/results/reference-sweeps.md`.

Default: one markdown table per group of suites: a row per method, a column per task with the mean
pretrained score (env step 0) -> the mean final score over the seeds finished there (the count in
brackets where it differs from the table's usual count), then each suite's mean optimizer steps and
training NFE per env step per trial. The statistics with intervals are the report's (`bench report`);
this is the overview.

`--runs`: the per-run view the findings in `docs/results/leaderboard.md` count from: every run's start -> final
per suite and task, how many runs of each method gained, held or fell, and head-to-head counts for method pairs.

`--trends REPORT_DIR`: the report's paired verdicts for the pairs whose published trends the findings weigh.

`--references`: `docs/results/reference-sweeps.md`, every run of the committed reference sweeps
(`results/reference-*/`, written by `scripts/reference.sh`).

    .venv/bin/python scripts/leaderboard_tables.py results/leaderboard
    .venv/bin/python scripts/leaderboard_tables.py results/leaderboard --tables metaworld,robosuite gym
    .venv/bin/python scripts/leaderboard_tables.py results/leaderboard --runs > docs/results/leaderboard-runs.md
    .venv/bin/python scripts/leaderboard_tables.py results --references > docs/results/reference-sweeps.md
    .venv/bin/python scripts/leaderboard_tables.py results/leaderboard --trends reports/leaderboard
"""

from __future__ import annotations

import argparse
import json
import textwrap
from pathlib import Path

import pandas as pd

from bench.analysis import final_rows, merge_samplers, samplers
from bench.results import load

# Pairs whose published trends the findings weigh: (method, the one it is compared with).
PAIRS = [("mix_grpo", "grpo"), ("dppo", "gaussian_ppo"), ("dlpo", "dlpo_beta0")]
# Two final scores (or a start and a final) closer than this, in normalized points, count as level.
LEVEL = 0.5


def runs(df: pd.DataFrame) -> pd.DataFrame:
    """Results rows -> one row per finished run (a seed's latest ok trial): suite, task, method, seed, start
    (the step-0 score), normalized_score (the final one), eval_sampler, grad_steps, nfe, env_steps."""
    final, _ = final_rows(df)
    first = df[df["eval_index"] == 0].set_index("trial_id")["normalized_score"]
    return final.assign(start=final["trial_id"].map(first))


def complete(r: pd.DataFrame) -> pd.DataFrame:
    """Runs as `runs` returns them -> only those of a (suite, method, seed) finished on every task of its
    suite: the seeds the report's per-suite aggregates use."""
    tasks = r.groupby("suite")["task"].nunique()
    have = r.groupby(["suite", "method", "seed"])["task"].transform("nunique")
    return r[have == r["suite"].map(tasks)]


def cells(df: pd.DataFrame) -> pd.DataFrame:
    """Results rows -> one row per (suite, task, method): start, final, seeds, grad_steps, nfe_per_step
    (means over the cell's finished seeds; a seed's latest trial only), sampler (the evaluation sampler(s))."""
    final = runs(df)
    final = final.assign(nfe_per_step=final["nfe"] / final["env_steps"])
    out = final.groupby(["suite", "task", "method"], sort=True).agg(
        start=("start", "mean"), final=("normalized_score", "mean"), seeds=("seed", "nunique"),
        grad_steps=("grad_steps", "mean"), nfe_per_step=("nfe_per_step", "mean"))
    sampler = final.groupby(["suite", "task", "method"], sort=True)[["eval_sampler"]].apply(samplers)
    return out.assign(sampler=sampler).reset_index()


def table(c: pd.DataFrame, suites: list[str]) -> str:
    """Markdown: methods x (tasks of `suites`, then per suite optimizer steps and NFE / env step)."""
    c = c[c["suite"].isin(suites)]
    tasks = [(s, t) for s in suites for t in sorted(c.loc[c["suite"] == s, "task"].unique())]
    usual = int(c["seeds"].mode().min()) if len(c) else 0
    head = ["method", "eval sampler", *(t for _, t in tasks)]
    for s in suites:
        head += [f"{s} optimizer steps", f"{s} NFE / env step"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for method in sorted(c["method"].unique()):
        m = c[c["method"] == method].set_index(["suite", "task"])
        row = [method, merge_samplers(m["sampler"])]
        for s, t in tasks:
            if (s, t) not in m.index:
                row.append("not yet")
                continue
            x = m.loc[(s, t)]
            n = f" ({x['seeds']})" if x["seeds"] != usual else ""
            row.append(f"{x['start']:.0f} -> {x['final']:.0f}{n}")
        for s in suites:
            ms = m.loc[s] if s in m.index.get_level_values(0) else None
            row += ["-", "-"] if ms is None else [f"{ms['grad_steps'].mean():,.0f}", f"{ms['nfe_per_step'].mean():.1f}"]
        lines.append("| " + " | ".join(row) + " |")
    return f"Seeds per cell: {usual}, or as bracketed.\n\n" + "\n".join(lines)


def _fmt(x: float, decimals: int) -> str:
    return f"{x:.{decimals}f}"


def _decimals(r: pd.DataFrame) -> int:
    """0 where every score is a whole number (Meta-World's success over 50 goals), else 1."""
    v = pd.concat([r["start"], r["normalized_score"]])
    return 0 if bool((v == v.round()).all()) else 1


def _sign(d: float) -> int:
    return 0 if abs(d) < LEVEL else (1 if d > 0 else -1)


def run_tables(r: pd.DataFrame, suite: str) -> str:
    """Markdown: per task of `suite`, methods x seeds, each cell that run's start -> final score."""
    r = r[r["suite"] == suite]
    dec, out = _decimals(r), []
    seeds = sorted(int(s) for s in r["seed"].unique())
    for task, t in r.groupby("task", sort=True):
        head = ["method", *(f"seed {s}" for s in seeds)]
        lines = [f"### {suite} / {task}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for method, m in t.groupby("method", sort=True):
            by = m.set_index(m["seed"].astype(int))
            row = [method] + [f"{_fmt(by.at[s, 'start'], dec)} -> {_fmt(by.at[s, 'normalized_score'], dec)}"
                              if s in by.index else "-" for s in seeds]
            lines.append("| " + " | ".join(row) + " |")
        out.append("\n".join(lines))
    return "\n\n".join(out)


def changes(r: pd.DataFrame) -> str:
    """Markdown: methods x suites, each cell `gained / held / fell` over that suite's runs (final vs start)."""
    suites = sorted(r["suite"].unique())
    r = r.assign(change=[_sign(f - s) for f, s in zip(r["normalized_score"], r["start"])])
    lines = ["| method | " + " | ".join(suites) + " |", "|" + "---|" * (len(suites) + 1)]
    for method, m in r.groupby("method", sort=True):
        row = [method]
        for suite in suites:
            c = m.loc[m["suite"] == suite, "change"]
            row.append(f"{(c > 0).sum()} / {(c == 0).sum()} / {(c < 0).sum()}" if len(c) else "-")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def versus(r: pd.DataFrame, pairs: list[tuple[str, str]]) -> str:
    """Markdown: per (a, b) pair and suite, over runs of both at the same (task, seed): how often a's
    final score is ahead of, level with or behind b's, and the same for the change from each one's start."""
    key = ["suite", "task", "seed"]
    lines = ["| a vs b | suite | paired runs | final: a ahead / level / behind | change: a ahead / level / behind |",
             "|---|---|---|---|---|"]
    for a, b in pairs:
        x = r[r["method"] == a].merge(r[r["method"] == b], on=key, suffixes=("_a", "_b"))
        for suite, g in x.groupby("suite", sort=True):
            fin = [_sign(p - q) for p, q in zip(g["normalized_score_a"], g["normalized_score_b"])]
            chg = [_sign((p - s) - (q - t)) for p, s, q, t in
                   zip(g["normalized_score_a"], g["start_a"], g["normalized_score_b"], g["start_b"])]
            cnt = [" / ".join(str(v.count(k)) for k in (1, 0, -1)) for v in (fin, chg)]
            lines.append(f"| {a} vs {b} | {suite} | {len(g)} | {cnt[0]} | {cnt[1]} |")
    return "\n".join(lines)


def runs_doc(df: pd.DataFrame, source: str) -> str:
    """The whole of `docs/results/leaderboard-runs.md` for results rows read from `source`."""
    r = runs(df)
    whole = complete(r)
    intro = (
        f"Generated from `{source}` by `scripts/leaderboard_tables.py {source} --runs`; do not edit by hand. "
        "A run is one seed's latest finished trial of a method on a task. Scores are normalized (success x 100 "
        "on manipulation, D4RL-style return on gym); start is the evaluation at env step 0 (the shared "
        f"checkpoint under the method's own sampler), final the last. Two scores closer than {LEVEL} points "
        "count as level. The counts take, like the report's per-suite aggregates, only the seeds a method has "
        "finished on every task of the suite; the tables show every finished run. The intervals and ranks are "
        "the report's (`reports/leaderboard/`).")
    parts = [
        "# Leaderboard runs, one by one", textwrap.fill(intro, 108, break_on_hyphens=False),
        "## Gained / held / fell, per method and suite", changes(whole),
        "## Head to head, same task and seed", versus(whole, PAIRS),
    ]
    for suite in sorted(r["suite"].unique()):
        parts += [f"## {suite}: start -> final per run", run_tables(r, suite)]
    return "\n\n".join(parts) + "\n"


# The committed reference sweeps and the commands of scripts/reference.sh that write them.
REFERENCES = {
    "reference-toy-quick": "bench run --suite toy --methods all --seeds 3",
    "reference-gym-hopper-quick": "bench run --suite gym --tasks hopper --methods dppo,gaussian_ppo,ncdpo --seeds 1 "
                                  "--set budget.env_steps=40000 --set budget.eval_every=8000",
    "reference-metaworld-quick": "bench run --suite metaworld --methods grpo,dppo (the README's first command); "
                                 "scripts/reference.sh adds --tasks pick-place-v3 --methods dlpo --seeds 1 where "
                                 "that trial has run",
    "reference-fpo-quick": "bench run --suite metaworld --tasks pick-place-v3 --methods fpo --seeds 2 (FPO's default "
                           "loss: the eps error on grid times)",
    "reference-fpo-velocity-quick": "the same with --set fpo.cfm_target=velocity --set fpo.t_sampler=uniform (the "
                                    "velocity error with t ~ U[0, 1), FPO's loss before the third fidelity review)",
}


def provenance(df) -> str:
    """One line on what a reference's rows were run with: the code's commit, the day, the demonstrations per
    task and the final evaluation's episodes (older references predate today's protocol; this says how)."""
    meta = df["meta"].map(json.loads)
    revs = ", ".join(sorted({m.get("git_rev", "?")[:7] for m in meta}))
    demos = ", ".join(str(n) for n in sorted({m["budget_spec"]["demo_episodes"] for m in meta}))
    final = ", ".join(str(int(n)) for n in sorted(set(df.sort_values("eval_index").groupby("trial_id")
                                                       ["eval_episodes"].last())))
    day = str(df["finished_at"].max())[:10]
    return (f"Run at commit {revs}, finished {day}: the budget's {demos} demonstrations per task, a final evaluation "
            f"of {final} episodes.")


def references_doc(results_root: Path) -> str:
    """The whole of `docs/results/reference-sweeps.md` from `results_root`/reference-*/."""
    intro = (
        "Generated from `results/reference-*/` by `scripts/leaderboard_tables.py results --references`; do not "
        "edit by hand. `bash scripts/reference.sh` reruns these sweeps (each `bench run` resumes) and their "
        "reports (`reports/reference-*/`). They are small: a change to the code is checked against them, and a "
        "change that moves their numbers is written in `docs/changelog.md`. Each cell is one run's normalized "
        "score at env step 0 (the shared checkpoint under the method's own evaluation sampler) -> at its final "
        "evaluation. One to three seeds: indicative only, never a ranking. Each sweep says when and with what it ran: "
        "one run before today's protocol (100 demonstrations per manipulation task, a 200-episode final "
        "evaluation) shows what that code gave, not what today's gives, until it is rerun.")
    parts = ["# Reference sweeps", textwrap.fill(intro, 108, break_on_hyphens=False)]
    for name, command in REFERENCES.items():
        d = results_root / name
        if not (d / "results.parquet").exists():
            continue
        df = load(d)
        r = runs(df)
        parts += [f"## `results/{name}/`", f"`{command}`", provenance(df)]
        for suite in sorted(r["suite"].unique()):
            parts.append(run_tables(r, suite))
    return "\n\n".join(parts) + "\n"


def trends_table(report_dir: Path, pairs: list[tuple[str, str]] = PAIRS) -> str:
    """Markdown: the report's paired verdict (`aggregates.json`) for each pair of `pairs` in each group that tests
    it, signed as `a - b`: cells, mean difference [95% CI], Holm-adjusted p of the paired t-test and of TOST, the
    detectable difference (80% power) and the verdict. Pairs a group does not test (a method did not learn
    there) are listed with the reason."""
    doc = json.loads((Path(report_dir) / "aggregates.json").read_text())
    lines = ["| a vs b | group | cells | a - b [95% CI] | p (Holm) | TOST ±5 p (Holm) | detectable difference | "
             "verdict |", "|---|---|---|---|---|---|---|---|"]
    for a, b in pairs:
        for g in doc["groups"]:
            label = f"{g['suite']} / {g['budget']}"
            hit = [q for q in g["pairs"] if {q["method"], q["versus"]} == {a, b}]
            if not hit:
                why = ", ".join(m for m in (a, b) if m in g["collapsed"])
                lines.append(f"| {a} vs {b} | {label} | - | - | - | - | - | not tested"
                             f"{': ' + why + ' did not learn here' if why else ''} |")
                continue
            q = hit[0]
            sign = 1 if q["method"] == a else -1
            m, lo, hi = (sign * q["mean"], *sorted((sign * q["low"], sign * q["high"])))
            mdd = "-" if q["mdd"] is None else f"{q['mdd']:.1f}"
            lines.append(f"| {a} vs {b} | {label} | {q['units']} | {m:+.1f} [{lo:+.1f}, {hi:+.1f}] | "
                         f"{q['p_holm']:.2g} | {q['p_tost_holm']:.2g} | {mdd} | {q['verdict']} |")
    return "\n".join(lines)


def power_table(report_dir: Path) -> str:
    """Markdown: each group's power line from the report (`aggregates.json`): pairs tested, cells per pair, pooled
    sd of the paired differences, the detectable difference at the strictest Holm threshold, the seeds per task
    a 5- or 10-point difference would need, and the methods that did not learn there."""
    doc = json.loads((Path(report_dir) / "aggregates.json").read_text())
    lines = ["| group | pairs tested | cells per pair | pooled sd | detectable difference | seeds/task for 5 points "
             "| for 10 points | did not learn here |", "|---|---|---|---|---|---|---|---|"]
    for g in doc["groups"]:
        pw = g["power"]
        if not pw.get("pairs"):
            continue
        need = {float(k): v for k, v in pw["seeds_for"].items()}
        fmt = lambda v: "-" if v is None else str(v)  # noqa: E731
        lines.append(f"| {g['suite']} / {g['budget']} | {pw['pairs']} | {pw['units']} | {pw['sd']:.1f} | "
                     f"{pw['mdd']:.1f} | {fmt(need[5.0])} | {fmt(need[10.0])} | "
                     f"{', '.join(sorted(g['collapsed'])) or '-'} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("--tables", nargs="+", default=["metaworld,robosuite", "gym"],
                    help="one comma-separated list of suites per table")
    ap.add_argument("--runs", action="store_true", help="print docs/results/leaderboard-runs.md instead")
    ap.add_argument("--references", action="store_true",
                    help="print docs/results/reference-sweeps.md from RESULTS/reference-*/ instead")
    ap.add_argument("--trends", type=Path, metavar="REPORT_DIR",
                    help="print the paired verdicts of the published-trend pairs from REPORT_DIR/aggregates.json")
    args = ap.parse_args()
    if args.trends:
        print(trends_table(args.trends) + "\n\n" + power_table(args.trends))
        return
    if args.references:
        print(references_doc(args.results), end="")
        return
    if args.runs:
        print(runs_doc(load(args.results), str(args.results)), end="")
        return
    c = cells(load(args.results))
    print("\n\n".join(table(c, group.split(",")) for group in args.tables))


if __name__ == "__main__":
    main()
