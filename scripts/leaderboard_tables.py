"""The README's per-task leaderboard tables, regenerated from a results directory.

One markdown table per group of suites: a row per method, a column per task with the mean pretrained
score (env step 0) -> the mean final score over the seeds finished there (the count in brackets where it
differs from the table's usual count), then each suite's mean optimizer steps and training NFE per env
step per trial. The statistics with intervals are the report's (`bench report`); this is the overview.

    .venv/bin/python scripts/leaderboard_tables.py results/leaderboard
    .venv/bin/python scripts/leaderboard_tables.py results/leaderboard --tables metaworld,robosuite gym
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from bench.analysis import final_rows, merge_samplers, samplers
from bench.results import load


def cells(df: pd.DataFrame) -> pd.DataFrame:
    """Results rows -> one row per (suite, task, method): start, final, seeds, grad_steps, nfe_per_step
    (means over the cell's finished seeds; a seed's latest trial only), sampler (the evaluation sampler(s))."""
    final, _ = final_rows(df)
    first = df[df["eval_index"] == 0].set_index("trial_id")["normalized_score"]
    final = final.assign(start=final["trial_id"].map(first), nfe_per_step=final["nfe"] / final["env_steps"])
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("--tables", nargs="+", default=["metaworld,robosuite", "gym"],
                    help="one comma-separated list of suites per table")
    args = ap.parse_args()
    c = cells(load(args.results))
    print("\n\n".join(table(c, group.split(",")) for group in args.tables))


if __name__ == "__main__":
    main()
