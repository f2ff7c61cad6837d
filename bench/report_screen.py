"""The report's first screen (which method, and how sure) and its paired tables (rules: bench/comparisons.py)."""

from __future__ import annotations

import math

from bench.analysis import Analysis, GroupResult
from bench.comparisons import power_sentence
from bench.paired import ALPHA, POWER


def paired_rules(margin: float) -> str:
    """The paragraph that states the paired tests, verdicts, ranks and the collapse rule."""
    return (f"Paired comparisons: methods on one (task, seed) share its demonstrations, evaluation states and seed "
            f"(within a policy family also its pretrained checkpoint), so each pair is compared on the differences "
            f"of its final scores over the (task, seed) cells both finished: a two-sided paired t-test with its 95% "
            f"t-interval, and an equivalence test (TOST, margin ±{margin:g} points); each test Holm-corrected over "
            f"the pairs of its group. A verdict 'X > Y' needs a Holm-adjusted p < {ALPHA:g}; 'similar' a "
            f"Holm-adjusted TOST p < {ALPHA:g}; anything else is unresolved. Rank = 1 + the methods a verdict puts "
            f"ahead. Detectable difference: at {POWER:.0%} power at the strictest Holm threshold. A method whose "
            "runs fell below their start by more than the evaluation noise (1.96 x the standard error of the "
            "change: binomial on success, the return's on locomotion) in most cells did not learn here: it is "
            "shown apart, neither tested nor ranked. Methods with one run per task are neither tested nor ranked.")


def _p(v: float) -> tuple[str, float]:
    if not math.isfinite(v):
        return "-", math.inf
    return (f"{v:.2g}" if v >= 1e-4 else f"{v:.1e}"), v


MANY_SEEDS = 1000


def _seeds(n: int | None) -> tuple[str, float]:
    if n is None or n > MANY_SEEDS:
        return f"> {MANY_SEEDS:,}", math.inf
    return str(n), n


def paired_table(r: GroupResult, margin: float) -> tuple[list[str], list[list]]:
    rows = [[p.method, p.versus, str(p.units), (f"{p.mean:+.1f} [{p.low:+.1f}, {p.high:+.1f}]", p.mean),
             _p(p.p), _p(p.p_holm), _p(p.p_tost_holm),
             (f"{p.mdd:.1f}", p.mdd) if math.isfinite(p.mdd) else "-",
             _seeds(p.seeds_needed), p.verdict]
            for p in r.pairs]
    return ["method", "versus", "(task, seed) cells", "mean difference [95% CI]", "p (paired t)", "p (Holm)",
            f"TOST ±{margin:g} p (Holm)", "detectable difference", "seeds/task to resolve the observed difference",
            "verdict"], rows


def collapsed_table(r: GroupResult) -> tuple[list[str], list[list]]:
    rows = [[m, f"{frac:.0%}", f"{r.pretrained[m]['iqm'][0]:.1f}", f"{r.aggregates[m]['iqm'][0]:.1f}"]
            for m, frac in sorted(r.collapsed.items())]
    return ["method", "cells that fell beyond the noise", "pretrained IQM", "final IQM"], rows


def verdict_sentence(r: GroupResult, margin: float) -> str:
    """The group's resolved verdicts in one sentence, then how many pairs stay unresolved."""
    if not r.pairs:
        return "No paired verdict: fewer than two methods with two or more runs per task."
    ahead = [p.verdict for p in r.pairs if p.winner is not None]
    similar = [f"{p.method} ~ {p.versus}" for p in r.pairs if p.verdict.startswith("similar")]
    open_ = sum(p.verdict == "unresolved" for p in r.pairs)
    parts = [f"ahead: {', '.join(ahead)}" if ahead else "no method is ahead of another",
             f"similar (within ±{margin:g}): {', '.join(similar)}" if similar else "",
             f"{open_} of {len(r.pairs)} pair(s) unresolved" if open_ else ""]
    return f"Paired verdicts (Holm over {len(r.pairs)} pair(s)): " + "; ".join(p for p in parts if p) + "."


def flags(r: GroupResult) -> list[str]:
    """Sentences for what a reader must not miss: methods that made no optimizer step, or did not learn."""
    out = []
    idle = sorted(m for m, c in r.compute.items() if m in r.aggregates and not c["grad_steps"] > 0)
    if idle:
        out.append(f"Made no optimizer step (their scores are the pretrained policy's): {', '.join(idle)}.")
    if r.collapsed:
        out.append(f"Did not learn here (most runs fell below their start beyond the noise): "
                   f"{', '.join(sorted(r.collapsed))}.")
    return out


def first_screen(result: Analysis, figs: list[dict], diagnostics: str | None) -> list[tuple]:
    """-> report sections: per group, the start -> final figure, the power line, the verdicts and flags."""
    out: list[tuple] = [("h2", "Which method, and how sure"),
                        ("p", "Per group: each method's final IQM with its 95% CI beside its pretrained start; "
                              "the paired verdicts and what the runs can resolve. Details follow below.")]
    for r, named in zip(result.groups, figs):
        g = r.group
        out.append(("h3", g.label))
        out.append(("figs", [(n, p) for n, (p, _) in named.items() if n.endswith("_headline")]))
        out += [("p", verdict_sentence(r, result.margin)), ("p", power_sentence(r.power, len(g.tasks)))]
        out += [("p", s) for s in flags(r)]
    if diagnostics:
        out.append(("links", [("Training diagnostics (each method's training curves)", diagnostics)]))
    return out
