"""Paired comparisons of two methods run on the same (task, seed) cells, with Holm's correction, equivalence
tests and power.

Conventions:
- A pair's units are the (task, seed) cells both methods finished: the same demonstrations, evaluation
  states and seed (and, within one policy family, the same pretrained checkpoint). d = x - y per unit, shape (n,).
- Difference test: the two-sided paired t-test (scipy.stats.ttest_rel), its 95% t-interval for mean(d).
- Equivalence: TOST with margin delta, p = max of the one-sided paired t-tests of mean(d) <= -delta and
  mean(d) >= delta (statsmodels' ttost_paired).
- Multiplicity: Holm's step-down adjustment over the pairs of a family (statsmodels' multipletests "holm");
  an adjusted p below ALPHA passes.
- Power: of the two-sided paired t-test at level alpha, from the noncentral t distribution (statsmodels'
  TTestPower). The minimum detectable difference is the |mean(d)| detected with probability POWER.
- Degenerate differences (sd 0): all equal to m != 0 is a difference (p 0); all zero is equivalence (TOST p 0)
  and no difference (p 1). Fewer than 2 units give no test (nan).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize
from scipy import stats as sps

ALPHA = 0.05
POWER = 0.80
MARGIN = 5.0  # points of normalized score: |mean difference| < MARGIN is "similar"
LEVEL = 0.95
MAX_UNITS = 10**6


def differences(x: np.ndarray, x_seeds: list[int], y: np.ndarray, y_seeds: list[int]) -> np.ndarray:
    """x (R_x, T), y (R_y, T) with their seeds -> (n,): x - y over the seeds both have, every task, seed-major."""
    common = sorted(set(x_seeds) & set(y_seeds))
    ix = [list(x_seeds).index(s) for s in common]
    iy = [list(y_seeds).index(s) for s in common]
    return (np.asarray(x, dtype=np.float64)[ix] - np.asarray(y, dtype=np.float64)[iy]).ravel()


def sample_sd(d: np.ndarray) -> float:
    """d (n,) -> the sample standard deviation (ddof 1); nan below 2 units."""
    return float(np.std(d, ddof=1)) if len(d) > 1 else math.nan


def paired_t(d: np.ndarray, level: float = LEVEL) -> tuple[float, float, float, float]:
    """d (n,) -> (mean, low, high, p): the mean difference, its t-interval at `level`, the two-sided p."""
    d = np.asarray(d, dtype=np.float64)
    n = len(d)
    if n < 2:
        return (float(d.mean()) if n else math.nan), math.nan, math.nan, math.nan
    m, sd = float(d.mean()), sample_sd(d)
    if sd == 0.0:
        return m, m, m, (1.0 if m == 0.0 else 0.0)
    half = float(sps.t.ppf(0.5 + level / 2, n - 1)) * sd / math.sqrt(n)
    p = float(2 * sps.t.sf(abs(m) / (sd / math.sqrt(n)), n - 1))
    return m, m - half, m + half, p


def tost(d: np.ndarray, margin: float = MARGIN) -> float:
    """d (n,) -> p of equivalence, -margin < mean(d) < margin (the larger one-sided p)."""
    d = np.asarray(d, dtype=np.float64)
    n = len(d)
    if n < 2:
        return math.nan
    m, sd = float(d.mean()), sample_sd(d)
    if sd == 0.0:
        return 0.0 if abs(m) < margin else 1.0
    se = sd / math.sqrt(n)
    p_low = float(sps.t.sf((m + margin) / se, n - 1))  # H0: mean <= -margin
    p_high = float(sps.t.cdf((m - margin) / se, n - 1))  # H0: mean >= margin
    return max(p_low, p_high)


def holm(p: list[float] | np.ndarray) -> np.ndarray:
    """(m,) p-values -> (m,) Holm-adjusted: sorted ascending, max over j <= i of (m - j) p_(j), capped at 1.
    nan entries stay nan and do not count in m."""
    p = np.asarray(p, dtype=np.float64)
    out = np.full(p.shape, math.nan)
    ok = np.flatnonzero(~np.isnan(p))
    if not len(ok):
        return out
    order = ok[np.argsort(p[ok], kind="stable")]
    m = len(order)
    adj = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out[order] = adj
    return out


def power(delta: float, sd: float, n: int, alpha: float = ALPHA) -> float:
    """Power of the two-sided paired t-test at level alpha to detect a mean difference delta with n units."""
    if n < 2 or not sd > 0:
        return math.nan
    df, ncp = n - 1, abs(delta) / (sd / math.sqrt(n))
    crit = float(sps.t.isf(alpha / 2, df))
    upper, lower = float(sps.nct.sf(crit, df, ncp)), float(sps.nct.cdf(-crit, df, ncp))
    # scipy returns nan for some far tails (e.g. ncp 30); there the lower tail is below alpha / 2 and negligible
    if math.isnan(upper):
        upper = 1.0 if ncp > crit else 0.0
    return upper + (0.0 if math.isnan(lower) else lower)


def detectable_difference(sd: float, n: int, alpha: float = ALPHA, target: float = POWER) -> float:
    """The smallest mean difference the paired t-test at level alpha detects with probability `target`
    (n units, sd of the differences); nan when n < 2 or sd is 0 or unknown."""
    if n < 2 or not sd > 0:
        return math.nan
    hi = sd
    while power(hi, sd, n, alpha) < target:
        hi *= 2
    return float(optimize.brentq(lambda x: power(x, sd, n, alpha) - target, 0.0, hi, xtol=1e-10))


def units_needed(delta: float, sd: float, alpha: float = ALPHA, target: float = POWER) -> int | None:
    """The fewest units (>= 2) with which the paired t-test at level alpha detects `delta` with probability
    `target`; None above MAX_UNITS or when sd is unknown. sd 0 needs 2 units."""
    if not sd >= 0 or delta == 0:
        return None
    if sd == 0:
        return 2
    lo, hi = 2, 2
    while power(delta, sd, hi, alpha) < target:
        lo, hi = hi, hi * 2
        if hi > MAX_UNITS:
            return None
    while lo < hi:
        mid = (lo + hi) // 2
        if power(delta, sd, mid, alpha) >= target:
            hi = mid
        else:
            lo = mid + 1
    return hi
