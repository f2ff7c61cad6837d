"""A group's paired verdicts, its power line, and the methods that did not learn there (bench/paired.py's tests
applied to the (runs x tasks) matrices of one (suite, budget)).

Rules (written into the report):
- Collapse: a run fell when final - start < -Z * sqrt(se_start^2 + se_final^2), each se its evaluation's standard
  error (`score_se`). A method whose runs fell in more than half of its (task, seed) cells did not learn here:
  it is shown apart and is neither tested nor ranked.
- Verdicts, over every pair of the remaining methods with >= 2 seeds in common (one family of Holm's correction):
  "X > Y" when the paired t-test's Holm-adjusted p < ALPHA; else "similar" when TOST's Holm-adjusted p < ALPHA
  (margin MARGIN points); else "unresolved".
- Rank = 1 + the number of methods verdict-ahead of it ('=k' shared), among the tested methods.
- Power, at the strictest Holm threshold ALPHA / pairs: each pair's minimum detectable difference from its own
  sd of differences; the group's from the pooled sd (root mean of the pairs' variances) at the median units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from bench import paired
from bench.paired import ALPHA, MARGIN, POWER

Z = 1.959963984540054  # the normal 97.5% quantile
DETECT = (5.0, 10.0)  # differences the power line prices in seeds per task
MIN_SEEDS = 2


@dataclass
class Pair:
    """One tested pair: method - versus, over `units` (task, seed) cells."""

    method: str
    versus: str
    units: int
    mean: float
    low: float
    high: float
    p: float
    p_holm: float
    p_tost: float
    p_tost_holm: float
    sd: float
    mdd: float
    seeds_needed: int | None  # per task, to detect the observed mean difference at POWER
    verdict: str

    @property
    def winner(self) -> str | None:
        """The method the verdict puts ahead, or None (similar, unresolved)."""
        return {f"{self.method} > {self.versus}": self.method, f"{self.versus} > {self.method}": self.versus}.get(
            self.verdict)


def score_se(rows: pd.DataFrame) -> pd.Series:
    """Evaluation rows -> the standard error of each row's normalized score.

    A task whose finite scores are all 100 x the success rate is scored by success: the binomial
    100 sqrt(p (1 - p) / episodes). Otherwise the score is an affine map of the mean return, whose slope is
    fitted from the task's rows, and se = |slope| return_std / sqrt(episodes). nan where it cannot be told."""
    out = pd.Series(math.nan, index=rows.index, dtype=np.float64)
    for _, g in rows.groupby(["suite", "task"], sort=False):
        s, n = g["normalized_score"].astype(np.float64), g["eval_episodes"].astype(np.float64)
        p = g["success_rate"].astype(np.float64)
        ok = s.notna()
        if ok.any() and np.allclose(s[ok], 100 * p[ok], rtol=0, atol=1e-6):
            out[g.index] = 100 * np.sqrt(p * (1 - p) / n)
            continue
        r = g["return_mean"].astype(np.float64)
        fit = ok & r.notna()
        if fit.sum() < 2 or float(r[fit].std()) == 0:
            continue
        slope = float(np.polyfit(r[fit], s[fit], 1)[0])
        out[g.index] = abs(slope) * g["return_std"].astype(np.float64) / np.sqrt(n)
    return out


def fell(start: np.ndarray, final: np.ndarray, se_start: np.ndarray, se_final: np.ndarray) -> np.ndarray:
    """Each (...) -> (...) bool: the run's final score lies below its start by more than the evaluation noise."""
    noise = Z * np.sqrt(np.asarray(se_start) ** 2 + np.asarray(se_final) ** 2)
    return (np.asarray(final) - np.asarray(start)) < -noise  # nan noise: False


def compare(matrices: dict[str, np.ndarray], seeds: dict[str, list[int]], alpha: float = ALPHA,
            margin: float = MARGIN) -> list[Pair]:
    """{method: (R_m, T)} -> one Pair per unordered pair (sorted names, method < versus) with >= MIN_SEEDS
    common seeds; Holm over all of them, for each test apart."""
    names = sorted(m for m in matrices if len(seeds[m]) >= MIN_SEEDS)
    raw = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            if len(set(seeds[a]) & set(seeds[b])) < MIN_SEEDS:
                continue
            d = paired.differences(matrices[a], seeds[a], matrices[b], seeds[b])
            raw.append((a, b, d, *paired.paired_t(d), paired.tost(d, margin)))
    p_holm = paired.holm([r[6] for r in raw])
    t_holm = paired.holm([r[7] for r in raw])
    strict = alpha / max(1, len(raw))
    n_tasks = next(iter(matrices.values())).shape[1] if matrices else 1
    out = []
    for (a, b, d, m, lo, hi, p, pt), ph, th in zip(raw, p_holm, t_holm):
        sd = paired.sample_sd(d)
        need = paired.units_needed(m, sd, strict)
        if ph < alpha:
            verdict = f"{a} > {b}" if m > 0 else f"{b} > {a}"
        elif th < alpha:
            verdict = f"similar (within ±{margin:g})"
        else:
            verdict = "unresolved"
        out.append(Pair(a, b, len(d), m, lo, hi, p, float(ph), pt, float(th), sd,
                        paired.detectable_difference(sd, len(d), strict),
                        None if need is None else math.ceil(need / n_tasks), verdict))
    return out


def ranks(names: list[str], pairs: list[Pair]) -> dict[str, str]:
    """Rank = 1 + the number of methods a verdict puts ahead; '=k' where ranks are shared."""
    ahead = {m: 0 for m in names}
    for p in pairs:
        if p.winner is not None:
            ahead[p.versus if p.winner == p.method else p.method] += 1
    r = {m: 1 + k for m, k in ahead.items()}
    counts = list(r.values())
    return {m: (f"={k}" if counts.count(k) > 1 else str(k)) for m, k in r.items()}


def power_line(pairs: list[Pair], n_tasks: int, alpha: float = ALPHA) -> dict:
    """The group's power: {"pairs", "alpha", "units", "sd", "mdd", "seeds_for": {delta: seeds per task | None}}."""
    if not pairs:
        return {"pairs": 0}
    strict = alpha / len(pairs)
    sds = np.array([p.sd for p in pairs])
    sd = float(np.sqrt(np.mean(sds ** 2)))
    units = int(np.median([p.units for p in pairs]))
    need = {delta: paired.units_needed(delta, sd, strict) for delta in DETECT}
    return {"pairs": len(pairs), "alpha": strict, "units": units, "sd": sd,
            "mdd": paired.detectable_difference(sd, units, strict),
            "seeds_for": {k: None if v is None else math.ceil(v / n_tasks) for k, v in need.items()}}


def power_sentence(pw: dict, n_tasks: int) -> str:
    """The power line in words."""
    if not pw.get("pairs"):
        return "No pair of methods has two or more seeds in common: nothing is tested."
    seeds = ", ".join(f"{d:g} points: {'> ' + str(paired.MAX_UNITS // n_tasks) if s is None else s}"
                      for d, s in pw["seeds_for"].items())
    return (f"Power: over {pw['pairs']} paired comparison(s) of {pw['units']} (task, seed) cells each, with a pooled "
            f"sd of paired differences of {pw['sd']:.1f} points, the smallest difference detected with "
            f"{POWER:.0%} power at the strictest Holm threshold ({ALPHA:g} / {pw['pairs']}) is "
            + (f"{pw['mdd']:.1f} points" if math.isfinite(pw["mdd"]) else "not defined (no spread)")
            + f"; seeds per task needed for a difference of {seeds}.")
