"""Aggregate statistics over (runs x tasks) normalized-score matrices, with stratified-bootstrap CIs.

Conventions (those of rliable 1.2.0, "Deep RL at the Edge of the Statistical Precipice"):
- A score matrix has shape (R, T): R runs (seeds) of one method on each of T tasks of one suite, on the
  0-100 normalized scale. Metric functions also accept leading batch axes, shape (..., R, T) -> (...).
- IQM: 25% trimmed mean of all R*T scores pooled (scipy.stats.trim_mean, which cuts int(0.25 n) at each end).
  Mean: mean over tasks of the per-task mean. Median: median over tasks of the per-task mean.
  Optimality gap: gamma - mean(min(score, gamma)), gamma = 100; lower is better.
- Stratified bootstrap: each replicate resamples the R runs with replacement independently within every
  task. The CI is the percentile interval: the (1-level)/2 and (1+level)/2 quantiles of the replicates
  (numpy's default linear interpolation). A constant matrix has a degenerate interval.
- Every bootstrap draws from its own np.random.Generator(PCG64) seeded by `stream_seed(seed, *labels)`, so the
  same inputs give the same intervals, and adding a method to a report never changes another one's intervals.
  (rliable itself resamples with numpy's global RNG; its numbers are used as a cross-check in the tests.)
- Probability of improvement P(X > Y): per task, the Mann-Whitney U of X against Y over n*m (ties count 1/2),
  averaged over tasks; X and Y are resampled independently (each stratified by task) for its CI.
- Performance profile at tau: mean over tasks of the fraction of runs with score > tau (strictly).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable

import numpy as np

DEFAULT_REPS = 2000
DEFAULT_SEED = 0
LEVEL = 0.95
GAMMA = 100.0
_CHUNK = 4_000_000  # elements per bootstrap chunk: bounds memory for large matrices


def stream_seed(*parts: object) -> int:
    """A 63-bit seed from labels (ints, strings) via SHA-256; stable across machines and Python runs."""
    text = "\x1f".join(repr(p) for p in parts)
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little") >> 1


def iqm(scores: np.ndarray) -> np.ndarray:
    """(..., R, T) -> (...): interquartile mean of the N = R*T pooled scores: the mean of the sorted scores
    [k, N - k) with k = int(0.25 N), as scipy.stats.trim_mean(scores, 0.25, axis=None) (rliable's IQM)."""
    s = np.asarray(scores, dtype=np.float64)
    flat = np.sort(s.reshape(s.shape[:-2] + (-1,)), axis=-1)
    k = int(0.25 * flat.shape[-1])
    return flat[..., k:flat.shape[-1] - k].mean(axis=-1)


def _iqm_replicates(scores: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """scores (..., R, T), idx (k, R, T) -> (k, ...): equals moveaxis(iqm(_resample(scores, idx)), -1, 0), faster.

    The N pooled scores are sorted once; a replicate is a count per original score, and its IQM weighs each sorted
    score by how many of its copies land at pooled positions [lo, N - lo)."""
    r, t = scores.shape[-2:]
    n, reps = r * t, idx.shape[0]
    lo, hi = int(0.25 * n), n - int(0.25 * n)
    dt = np.int16 if n < 2**15 else np.int64
    flat = scores.reshape(scores.shape[:-2] + (n,))
    order = np.argsort(flat, axis=-1, kind="stable")
    vals = np.take_along_axis(flat, order, axis=-1)
    ids = (idx * t + np.arange(t)).reshape(reps, n) + n * np.arange(reps)[:, None]
    counts = np.bincount(ids.ravel(), minlength=reps * n).reshape(reps, n).astype(dt)
    c = counts[:, order]  # (k, ..., N), each leading index in its own sorted order
    cum = np.cumsum(c, axis=-1, dtype=dt)
    w = np.minimum(cum, hi).astype(dt)
    w -= np.maximum(cum - c, lo).astype(dt)
    np.maximum(w, 0, out=w)
    return np.einsum("k...n,...n->k...", w, vals) / (hi - lo)


def mean(scores: np.ndarray) -> np.ndarray:
    """(..., R, T) -> (...): mean over tasks of the per-task mean over runs."""
    return np.asarray(scores, dtype=np.float64).mean(axis=-2).mean(axis=-1)


def median(scores: np.ndarray) -> np.ndarray:
    """(..., R, T) -> (...): median over tasks of the per-task mean over runs."""
    return np.median(np.asarray(scores, dtype=np.float64).mean(axis=-2), axis=-1)


def optimality_gap(scores: np.ndarray, gamma: float = GAMMA) -> np.ndarray:
    """(..., R, T) -> (...): gamma - mean(min(score, gamma)) over runs and tasks."""
    s = np.minimum(np.asarray(scores, dtype=np.float64), gamma)
    return gamma - s.reshape(s.shape[:-2] + (-1,)).mean(axis=-1)


METRICS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "iqm": iqm, "mean": mean, "median": median, "optimality_gap": optimality_gap}
HIGHER_IS_BETTER = {"iqm": True, "mean": True, "median": True, "optimality_gap": False}


def stratified_indices(rng: np.random.Generator, n_runs: int, n_tasks: int, reps: int) -> np.ndarray:
    """-> (reps, R, T) int: run indices drawn with replacement, independently per task and replicate."""
    return rng.integers(0, n_runs, size=(reps, n_runs, n_tasks))


def _resample(scores: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """scores (..., R, T), idx (k, R, T) -> (..., k, R, T): the same replicates for every leading index."""
    return scores[..., idx, np.arange(scores.shape[-1])]


def _percentile_ci(boot: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray]:
    """boot (reps, ...) -> (low (...), high (...))."""
    lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2], axis=0)
    return lo, hi


def _chunks(reps: int, per_rep: int) -> list[slice]:
    step = max(1, _CHUNK // max(1, per_rep))
    return [slice(i, min(i + step, reps)) for i in range(0, reps, step)]


def bootstrap(scores: np.ndarray, func: Callable[[np.ndarray], np.ndarray], reps: int = DEFAULT_REPS,
              seed: int = DEFAULT_SEED, level: float = LEVEL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """scores (..., R, T), func (..., R, T) -> (...) -> (point, low, high), each of shape (...).

    Leading axes (e.g. the points of a learning curve) share the replicates: a replicate resamples whole runs.
    """
    s = np.asarray(scores, dtype=np.float64)
    r, t = s.shape[-2:]
    point = np.asarray(func(s))
    idx = stratified_indices(np.random.default_rng(seed), r, t, reps)
    if func is iqm:
        parts = [_iqm_replicates(s, idx[c]) for c in _chunks(reps, s.size)]
    else:
        parts = [np.moveaxis(np.asarray(func(_resample(s, idx[c]))), -1, 0) for c in _chunks(reps, s.size)]
    lo, hi = _percentile_ci(np.concatenate(parts, axis=0), level)
    return point, lo, hi


def interval_estimates(score_dict: dict[str, np.ndarray], metrics: list[str] | None = None,
                       reps: int = DEFAULT_REPS, seed: int = DEFAULT_SEED, level: float = LEVEL,
                       label: str = "") -> dict[str, dict[str, tuple[float, float, float]]]:
    """{method: (R_m, T)} -> {method: {metric: (point, low, high)}}; R may differ between methods."""
    out: dict[str, dict[str, tuple[float, float, float]]] = {}
    for method in sorted(score_dict):
        out[method] = {}
        for name in metrics or list(METRICS):
            p, lo, hi = bootstrap(score_dict[method], METRICS[name], reps,
                                  stream_seed(seed, label, method, name), level)
            out[method][name] = (float(p), float(lo), float(hi))
    return out


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """x (..., n, T), y (..., m, T) -> (...): mean over tasks of P(X_t > Y_t) + P(X_t = Y_t) / 2,
    computed as (1 + mean(sign(x - y))) / 2 over the n*m pairs of each task."""
    x = np.asarray(x, dtype=np.float64)[..., :, None, :]
    y = np.asarray(y, dtype=np.float64)[..., None, :, :]
    per_task = 0.5 + 0.5 * np.sign(x - y).mean(axis=(-3, -2))
    return per_task.mean(axis=-1)


def probability_of_improvement_ci(x: np.ndarray, y: np.ndarray, reps: int = DEFAULT_REPS, seed: int = DEFAULT_SEED,
                                  level: float = LEVEL) -> tuple[float, float, float]:
    """x (n, T), y (m, T) -> (point, low, high); x and y resampled independently, stratified by task."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"x has {x.shape[1]} tasks, y has {y.shape[1]}: they must be the same tasks")
    rng = np.random.default_rng(seed)
    ix = stratified_indices(rng, x.shape[0], x.shape[1], reps)
    iy = stratified_indices(rng, y.shape[0], y.shape[1], reps)
    boot = np.concatenate([probability_of_improvement(_resample(x, ix[c]), _resample(y, iy[c]))
                           for c in _chunks(reps, x.shape[0] * y.shape[0] * x.shape[1])])
    lo, hi = _percentile_ci(boot, level)
    return float(probability_of_improvement(x, y)), float(lo), float(hi)


def improvement_matrix(score_dict: dict[str, np.ndarray], reps: int = DEFAULT_REPS, seed: int = DEFAULT_SEED,
                       level: float = LEVEL, label: str = "") -> dict[tuple[str, str], tuple[float, float, float]]:
    """{method: (R_m, T)} -> {(x, y): (P(x > y), low, high)} for every ordered pair x != y.

    Each unordered pair is bootstrapped once; P(y > x) = 1 - P(x > y) (ties count 1/2), with the interval mirrored.
    """
    names, out = sorted(score_dict), {}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            p, lo, hi = probability_of_improvement_ci(score_dict[a], score_dict[b], reps,
                                                      stream_seed(seed, label, "poi", a, b), level)
            out[(a, b)] = (p, lo, hi)
            out[(b, a)] = (1.0 - p, 1.0 - hi, 1.0 - lo)
    return out


def performance_profile(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """scores (..., R, T), taus (K,) -> (..., K): mean over tasks of the fraction of runs scoring > tau."""
    s = np.asarray(scores, dtype=np.float64)[..., None]
    return (s > np.asarray(taus, dtype=np.float64)).mean(axis=-3).mean(axis=-2)


def performance_profile_ci(scores: np.ndarray, taus: np.ndarray, reps: int = DEFAULT_REPS, seed: int = DEFAULT_SEED,
                           level: float = LEVEL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """scores (R, T), taus (K,) -> (point (K,), low (K,), high (K,))."""
    taus = np.asarray(taus, dtype=np.float64)
    s = np.asarray(scores, dtype=np.float64)
    idx = stratified_indices(np.random.default_rng(seed), s.shape[0], s.shape[1], reps)
    boot = np.concatenate([performance_profile(_resample(s, idx[c]), taus)
                           for c in _chunks(reps, s.size * len(taus))])
    lo, hi = _percentile_ci(boot, level)
    return performance_profile(s, taus), lo, hi


def common_grid(xs: list[np.ndarray], n: int = 32) -> np.ndarray:
    """Run curves' x values (each (P_i,), increasing) -> (G,) grid: n points evenly spaced from the smallest first x
    to the largest last x over the runs (G = 1 if that span is empty)."""
    lo = min(float(x[0]) for x in xs)
    hi = max(float(x[-1]) for x in xs)
    if not hi > lo:
        return np.array([hi])
    return np.linspace(lo, hi, n)


def interpolate(x: np.ndarray, y: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """One run's curve x (P,) increasing, y (P,) -> (G,): piecewise-linear interpolation at the grid points; before
    the run's first x it holds the first score, after its last x (its budget spent) the final score (np.interp)."""
    return np.interp(np.asarray(grid, dtype=np.float64), np.asarray(x, dtype=np.float64),
                     np.asarray(y, dtype=np.float64))


def curve_ci(curves: np.ndarray, func: Callable[[np.ndarray], np.ndarray] = iqm, reps: int = DEFAULT_REPS,
             seed: int = DEFAULT_SEED, level: float = LEVEL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """curves (G, R, T): scores at G grid points -> (point (G,), low (G,), high (G,)); whole runs are resampled."""
    return bootstrap(curves, func, reps, seed, level)
