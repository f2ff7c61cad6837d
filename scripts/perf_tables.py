"""The latest `bench perf` run's tables in docs/notes/performance.md, generated from the run's own JSON
(`bench perf ... --json docs/notes/perf-<date>.json`), so the page quotes only numbers that run measured;
tests/test_docs.py keeps the block equal to this script's output.

    .venv/bin/python scripts/perf_tables.py docs/notes/perf-2026-12-21.json   # rewrites the block
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

PAGE = Path(__file__).resolve().parent.parent / "docs" / "notes" / "performance.md"
START, END = "<!-- generated: perf -->", "<!-- end generated: perf -->"
MILLION = 1_000_000


def tables(run: dict, source: str) -> str:
    """-> the Markdown block of one `bench perf --json` output (its methods, peers and report timing)."""
    lines = [f"From `{source}` (`scripts/perf_tables.py`); {run['machine']}; `{run['suite']}`, `{run['budget']}` "
             "presets, one measured run (steady state: after warm-up iterations).", "",
             "| method | task | env steps/s | ceiling (its envs) | fraction | split env / sample / value / update "
             "| NFE per env step | peak RSS | 1M env steps of training would take |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in run["methods"]:
        if "error" in r:
            lines.append(f"| {r['method']} | {r.get('task', '')} | failed: {r['error']} | | | | | | |")
            continue
        s = r["split_s"]
        total = max(sum(s.values()), 1e-9)
        split = " / ".join(f"{100 * s[k] / total:.0f}%" for k in ("env", "sample", "value", "update"))
        lines.append(f"| {r['method']} | {r['task']} | {r['env_steps_per_s']:,.0f} "
                     f"| {r['ceiling_env_steps_per_s']:,.0f} | {100 * r['fraction_of_ceiling']:.1f}% | {split} "
                     f"| {r['nfe_per_env_step']:.1f} "
                     f"| {r['peak_rss_mb']:,.0f} MB | ~{MILLION / r['env_steps_per_s'] / 60:.0f} min |")
    peers = run.get("peers", {})
    if peers:
        lines += ["", "| peer measurement | result |", "|---|---|"]
        if "sb3" in peers:
            p = peers["sb3"]
            lines.append(f"| Gaussian PPO vs SB3 PPO, Hopper-v5, identical hyperparameters, whole 2,048-step rollouts "
                         f"({p['ours_env_steps']:,} vs {p['sb3_env_steps']:,} env steps) "
                         f"| {p['ours_env_steps_per_s']:,.0f} vs {p['sb3_env_steps_per_s']:,.0f} env steps/s "
                         f"(x{p['ratio']:.2f}) |")
        for precision, r in peers.get("dppo", {}).items():
            s = r["split_s"]
            lines.append(f"| DPPO, one whole iteration at the reference Hopper config, {precision} "
                         f"| {r['wall_s']:.1f} s for {r['chunk_steps'] * r['act_steps']:,} env steps as the reference "
                         f"counts them ({r['env_steps']:,} executed): env {s['env']:.1f} s, "
                         f"sampling {s['sample']:.1f} s, value {s['value']:.1f} s, update {s['update']:.1f} s |")
    if "report_s" in run:
        n, secs = run["report_s"]["trials"], run["report_s"]["seconds"]
        lines.append(f"| `bench report`, {n:,} synthetic trials | {secs:.1f} s |" if peers
                     else f"\n`bench report` on {n:,} synthetic trials: {secs:.1f} s.")
    return "\n".join(lines)


def block(path: Path) -> str:
    rel = path.resolve().relative_to(PAGE.parents[2])
    return f"{START}\n{tables(json.loads(path.read_text()), str(rel))}\n{END}"


def main(argv: list[str]) -> None:
    path = Path(argv[0])
    text = PAGE.read_text()
    if START in text:
        head, rest = text.split(START, 1)
        text = head + block(path) + rest.split(END, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + block(path) + "\n"
    PAGE.write_text(text)
    print(f"wrote {PAGE}")


if __name__ == "__main__":
    main(sys.argv[1:])
