"""The diagnostics page of `bench report`: per (suite, method), every per-iteration metric of
curves.parquet against env steps, the median across seeds with its interquartile range, one line per
task, so a collapsing KL or an exploding value loss shows at a glance. Written as diagnostics.md and a
self-contained diagnostics.html beside the leaderboard; figures under figures/diag_*.png|svg."""

from __future__ import annotations

import base64
import html
import math
from pathlib import Path

import numpy as np
import pandas as pd

from bench import stats
from bench.curves import CURVE_COLUMNS
from bench.names import safe_name

GRID_POINTS = 32


def metric_bands(runs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Runs [(env_steps (P_i,), values (P_i,))] -> (grid (G,), median (G,), q25 (G,), q75 (G,)) across runs,
    each run interpolated onto the common grid (`stats.common_grid`, `stats.interpolate`)."""
    grid = stats.common_grid([x for x, _ in runs], GRID_POINTS)
    mat = np.stack([stats.interpolate(x, y, grid) for x, y in runs])  # (R, G)
    return grid, np.median(mat, axis=0), np.quantile(mat, 0.25, axis=0), np.quantile(mat, 0.75, axis=0)


def metric_runs(curves: pd.DataFrame, name: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """One task's curve rows -> [(env_steps (P_i,), values (P_i,))] per trial, keeping the iterations where
    the metric is reported (e.g. no policy loss during a critic warm-up, no KL on an iteration whose groups
    were all degenerate); a trial that never reports it is left out."""
    out = []
    for _, g in curves.groupby("trial_id", sort=True):
        keep = g[name].notna().to_numpy()
        if keep.any():
            out.append((g["env_steps"].to_numpy(np.float64)[keep], g[name].to_numpy(np.float64)[keep]))
    return out


def metric_names(curves: pd.DataFrame) -> list[str]:
    extra = [c for c in curves.columns if c not in CURVE_COLUMNS and curves[c].notna().any()]
    return sorted(extra) + ["nfe", "grad_steps"]


def figure(curves: pd.DataFrame, title: str):
    """One (suite, method)'s curves -> a matplotlib Figure, one panel per metric."""
    from matplotlib.figure import Figure

    from bench.plots import colors

    names, tasks = metric_names(curves), sorted(curves["task"].unique())
    cols = colors(tasks)
    n = len(names)
    ncol = min(3, n)
    fig = Figure(figsize=(4.2 * ncol, 2.8 * math.ceil(n / ncol)), layout="constrained")
    for k, name in enumerate(names):
        ax = fig.add_subplot(math.ceil(n / ncol), ncol, k + 1)
        for task in tasks:
            runs = metric_runs(curves[curves["task"] == task], name)
            if not runs:
                continue
            grid, med, lo, hi = metric_bands(runs)
            lone = min(len(x) for x, _ in runs) < 2  # a one-iteration run: a line of one point is invisible
            ax.plot(grid, med, color=cols[task], marker="o" if lone else None,
                    label=f"{task} ({len(runs)} run{'' if len(runs) == 1 else 's'})")
            ax.fill_between(grid, lo, hi, color=cols[task], alpha=0.2, linewidth=0)
        ax.set_title(name)
        ax.set_xlabel("env steps")
    labelled = [ax for ax in fig.axes if ax.get_legend_handles_labels()[0]]
    if labelled:
        labelled[0].legend(fontsize=7)
    fig.suptitle(f"{title}: median across seeds, IQR shaded")
    return fig


def write_page(curves: pd.DataFrame, out_dir: Path) -> list[Path]:
    """diagnostics.md and diagnostics.html (and their figures); nothing when there are no curves."""
    import matplotlib

    from bench.plots import RC, _render

    if not len(curves):
        return []
    out_dir = Path(out_dir)
    (out_dir / "figures").mkdir(parents=True, exist_ok=True)
    md = ["# diffrl-bench training diagnostics", "",
          "Per (suite, method): each metric a method reports per iteration, against env steps; the line is the "
          "median across seeds (one line per task), the band the interquartile range.", ""]
    body = [f"<h1>diffrl-bench training diagnostics</h1><p>{html.escape(md[2])}</p>"]
    for (suite, budget, method), c in curves.groupby(["suite", "budget", "method"], sort=True):
        name = safe_name(f"diag_{suite}_{budget}_{method}")
        with matplotlib.rc_context(RC):
            png, svg = _render(figure(c, f"{suite} / {budget} / {method}"))
        (out_dir / "figures" / f"{name}.png").write_bytes(png)
        (out_dir / "figures" / f"{name}.svg").write_bytes(svg)
        md += [f"## {suite} / {budget} / {method}", "", f"![{name}](figures/{name}.png) ([SVG](figures/{name}.svg))",
               ""]
        body.append(f"<h2>{html.escape(f'{suite} / {budget} / {method}')}</h2><img alt=\"{name}\" "
                    f"src=\"data:image/png;base64,{base64.b64encode(png).decode()}\">")
    (out_dir / "diagnostics.md").write_text("\n".join(md) + "\n")
    head = "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>diffrl-bench diagnostics</title></head><body>\n"
    (out_dir / "diagnostics.html").write_text(head + "\n".join(body) + "\n</body></html>\n")
    return [out_dir / "diagnostics.md", out_dir / "diagnostics.html"]
