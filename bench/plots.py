"""Figures for `bench report`, each rendered to PNG and SVG bytes that are identical for identical inputs.

Determinism: figures are built on matplotlib.figure.Figure (no pyplot state), under a fixed rc context
(`svg.hashsalt`, SVG text kept as text, fixed font), and saved without the Date / Software metadata.
"""

from __future__ import annotations

import io
import math

import numpy as np

from bench.analysis import AXES, Group, GroupResult

RC = {"svg.hashsalt": "diffrl-bench", "svg.fonttype": "none", "font.family": "DejaVu Sans", "font.size": 9,
      "axes.grid": True, "grid.alpha": 0.3, "path.simplify": True}
METRIC_TITLES = {"iqm": "IQM", "mean": "Mean", "median": "Median", "optimality_gap": "Optimality gap"}


def _render(fig) -> tuple[bytes, bytes]:
    png, svg = io.BytesIO(), io.BytesIO()
    fig.savefig(png, format="png", metadata={"Software": None})
    fig.set_layout_engine("none")  # keep the layout of the first draw: the SVG has the same one, computed once
    fig.savefig(svg, format="svg", metadata={"Date": None, "Creator": None})
    return png.getvalue(), svg.getvalue()


def colors(methods: list[str]) -> dict[str, tuple]:
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if len(methods) <= 10 else "tab20"]
    return {m: cmap(i % cmap.N) for i, m in enumerate(methods)}


def aggregate_intervals(g: Group, agg: dict) -> object:
    from matplotlib.figure import Figure

    names = sorted(agg, key=lambda m: -agg[m]["iqm"][0])
    cols = colors(g.methods)
    fig = Figure(figsize=(10, 0.9 + 0.32 * max(2, len(names))), dpi=100, layout="constrained")
    axs = fig.subplots(1, 4, sharey=True)
    for ax, metric in zip(axs, METRIC_TITLES):
        for i, m in enumerate(names):
            p, lo, hi = agg[m][metric]
            ax.plot([lo, hi], [i, i], color=cols[m], lw=5, alpha=0.55, solid_capstyle="butt")
            ax.plot([p], [i], "|", color="black", ms=12)
        ax.set_title(METRIC_TITLES[metric])
        ax.set_xlabel("normalized score" + (" (lower is better)" if metric == "optimality_gap" else ""))
    axs[0].set_yticks(range(len(names)), names)
    axs[0].invert_yaxis()
    fig.suptitle(f"{g.label}: 95% stratified-bootstrap CIs")
    return fig


def headline(r: GroupResult) -> object:
    """Each method's final IQM with its 95% CI (a bar; none with one run per task), its pretrained IQM (an open
    circle) and an arrow from start to final; methods that did not learn here are marked."""
    from matplotlib.figure import Figure

    g, agg = r.group, r.aggregates
    names = sorted(agg, key=lambda m: (-agg[m]["iqm"][0], m))
    cols = colors(g.methods)
    fig = Figure(figsize=(7, 0.9 + 0.34 * max(2, len(names))), dpi=100, layout="constrained")
    ax = fig.subplots()
    for i, m in enumerate(names):
        p, lo, hi = agg[m]["iqm"]
        start = r.pretrained[m]["iqm"][0]
        if len(g.seeds[m]) > 1:
            ax.plot([lo, hi], [i, i], color=cols[m], lw=5, alpha=0.55, solid_capstyle="butt")
        ax.annotate("", xy=(p, i), xytext=(start, i), arrowprops={"arrowstyle": "->", "color": "0.4", "lw": 1})
        ax.plot([start], [i], "o", mfc="white", mec="0.3", ms=6)
        ax.plot([p], [i], "o", color=cols[m], mec="black", ms=6)
    labels = [f"{m}  ({r.ranks[m]}{', did not learn' if m in r.collapsed else ''})" for m in names]
    ax.set_yticks(range(len(names)), labels)
    ax.invert_yaxis()
    ax.set_xlabel("IQM normalized score: open circle pretrained, dot final, bar 95% CI")
    ax.set_title(f"{g.label}: start -> final (rank by paired tests)")
    return fig


def performance_profiles(g: Group, taus: np.ndarray, prof: dict) -> object:
    from matplotlib.figure import Figure

    cols = colors(g.methods)
    fig = Figure(figsize=(6, 3.8), dpi=100, layout="constrained")
    ax = fig.subplots()
    for m, (p, lo, hi) in prof.items():
        ax.plot(taus, p, color=cols[m], label=m)
        ax.fill_between(taus, lo, hi, color=cols[m], alpha=0.2, lw=0)
    ax.set_xlabel(r"normalized score $\tau$")
    ax.set_ylabel(r"fraction of runs with score > $\tau$")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{g.label}: performance profiles")
    ax.legend(fontsize=7, loc="upper right")
    return fig


def improvement_heatmap(g: Group, poi: dict) -> object:
    from matplotlib.figure import Figure

    names = sorted(g.matrices)
    n = len(names)
    fig = Figure(figsize=(2.2 + 1.05 * max(n, 2), 1.4 + 0.7 * max(n, 2)), dpi=100, layout="constrained")
    ax = fig.subplots()
    mat = np.full((n, n), np.nan)
    for i, a in enumerate(names):
        for j, b in enumerate(names):
            if a != b:
                mat[i, j] = poi[(a, b)][0]
    im = ax.imshow(mat, vmin=0, vmax=1, cmap="RdBu_r", aspect="auto")
    for i, a in enumerate(names):
        for j, b in enumerate(names):
            if a != b:
                p, lo, hi = poi[(a, b)]
                ax.text(j, i, f"{p:.2f}\n[{lo:.2f}, {hi:.2f}]", ha="center", va="center", fontsize=7,
                        color="white" if abs(p - 0.5) > 0.3 else "black")
    ax.set_xticks(range(n), names, rotation=30, ha="right")
    ax.set_yticks(range(n), names)
    ax.grid(False)
    ax.set_xlabel("Y")
    ax.set_ylabel("X")
    ax.set_title(f"{g.label}: P(X > Y), 95% CI")
    fig.colorbar(im, ax=ax, shrink=0.8)
    return fig


def efficiency_curves(g: Group, eff: dict, axis: str) -> object:
    from matplotlib.figure import Figure

    cols = colors(g.methods)
    fig = Figure(figsize=(6, 3.8), dpi=100, layout="constrained")
    ax = fig.subplots()
    for (ax_name, m), (grid, p, lo, hi) in sorted(eff.items()):
        if ax_name != axis:
            continue
        style = {"marker": "o"} if len(grid) == 1 else {}
        ax.plot(grid, p, color=cols[m], label=m, **style)
        ax.fill_between(grid, lo, hi, color=cols[m], alpha=0.2, lw=0)
    ax.set_xlabel(AXES[axis])
    ax.set_ylabel("IQM normalized score")
    ax.set_title(f"{g.label}: IQM vs {AXES[axis]}")
    ax.legend(fontsize=7)
    return fig


def task_curves(g: Group, curves: dict) -> object:
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    cols = colors(g.methods)
    nc = min(4, len(g.tasks))
    nr = math.ceil(len(g.tasks) / nc)
    fig = Figure(figsize=(3.3 * nc, 2.5 * nr + 0.4), dpi=100, layout="constrained")
    axs = np.atleast_1d(fig.subplots(nr, nc, squeeze=False)).ravel()
    for ax, task in zip(axs, g.tasks):
        for m in g.methods:
            if (task, m) not in curves:
                continue
            grid, p, lo, hi, n = curves[(task, m)]
            ax.plot(grid, p, color=cols[m], **({"marker": "o"} if len(grid) == 1 else {}))
            ax.fill_between(grid, lo, hi, color=cols[m], alpha=0.2, lw=0)
        seeds = sorted({curves[(task, m)][4] for m in g.methods if (task, m) in curves})
        ax.set_title(f"{task} (seeds: {'/'.join(map(str, seeds))})")
        ax.set_xlabel("env steps")
        ax.set_ylabel("normalized score")
    for ax in axs[len(g.tasks):]:
        ax.set_visible(False)
    handles = [Line2D([], [], color=cols[m]) for m in g.methods]
    fig.legend(handles, g.methods, loc="outside lower center", ncols=min(len(g.methods), 6), fontsize=8)
    fig.suptitle(f"{g.label}: per-task learning curves (mean over seeds, 95% bootstrap CI)")
    return fig


def group_figures(r: GroupResult) -> dict[str, tuple[bytes, bytes]]:
    """One analysis group -> {figure name: (png, svg)}, in a fixed order."""
    import matplotlib

    g = r.group
    out = {}
    with matplotlib.rc_context(RC):
        builders = []
        if g.matrices:
            builders += [("headline", lambda: headline(r)),
                         ("aggregates", lambda: aggregate_intervals(g, r.aggregates)),
                         ("profiles", lambda: performance_profiles(g, r.taus, r.profiles))]
            if len(g.matrices) > 1:
                builders.append(("improvement", lambda: improvement_heatmap(g, r.poi)))
            builders += [(f"efficiency_{a}", lambda a=a: efficiency_curves(g, r.efficiency, a)) for a in AXES]
        if r.task_curves:
            builders.append(("task_curves", lambda: task_curves(g, r.task_curves)))
        for name, build in builders:
            out[name] = _render(build())
    return out
