"""Paired statistics (bench/paired.py, bench/comparisons.py) against scipy and statsmodels on fixed inputs,
the power line on synthetic tables of known variance, and the collapse rule."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.power import TTestPower
from statsmodels.stats.weightstats import ttost_paired

from bench import comparisons, paired

pytestmark = pytest.mark.fast

X = np.array([62.0, 48, 55, 71, 40, 66, 58, 49, 60, 52])
Y = np.array([50.0, 47, 41, 60, 43, 51, 50, 38, 55, 49])


def test_paired_t_is_scipys_ttest_rel_with_its_interval():
    m, lo, hi, p = paired.paired_t(X - Y)
    ref = sps.ttest_rel(X, Y)
    ci = ref.confidence_interval(0.95)
    assert math.isclose(p, ref.pvalue, rel_tol=1e-12) and math.isclose(m, float(np.mean(X - Y)))
    assert math.isclose(lo, ci.low, rel_tol=1e-12) and math.isclose(hi, ci.high, rel_tol=1e-12)


@pytest.mark.parametrize("margin", [2.0, 5.0, 12.0])
def test_tost_is_statsmodels_ttost_paired(margin):
    want = ttost_paired(X, Y, -margin, margin)[0]
    assert math.isclose(paired.tost(X - Y, margin), want, rel_tol=1e-10)
    close = Y + np.array([0.5, -1, 1.5, 0, -0.5, 1, -1.5, 0.5, 0, 1])
    assert math.isclose(paired.tost(close - Y, margin), ttost_paired(close, Y, -margin, margin)[0], rel_tol=1e-10)


def test_holm_is_statsmodels_holm_and_leaves_nan_out():
    p = np.array([0.01, 0.04, 0.03, 0.005, 0.2, 0.0001])
    np.testing.assert_allclose(paired.holm(p), multipletests(p, method="holm")[1], rtol=1e-12)
    with_nan = paired.holm([0.01, math.nan, 0.04])
    assert math.isnan(with_nan[1])
    np.testing.assert_allclose(with_nan[[0, 2]], multipletests([0.01, 0.04], method="holm")[1])


@pytest.mark.parametrize("n,alpha", [(10, 0.05), (30, 0.05 / 45), (6, 0.01)])
def test_power_and_detectable_difference_are_statsmodels_ttestpower(n, alpha):
    sd = 12.0
    ref = TTestPower()
    assert math.isclose(paired.power(7.0, sd, n, alpha), ref.power(7.0 / sd, n, alpha), rel_tol=1e-9)
    mdd = paired.detectable_difference(sd, n, alpha)
    assert math.isclose(mdd / sd, ref.solve_power(None, nobs=n, alpha=alpha, power=0.8), rel_tol=1e-5)
    need = paired.units_needed(mdd * 1.0001, sd, alpha)
    assert need == n and paired.power(mdd, sd, need - 1, alpha) < 0.8


def test_degenerate_differences():
    assert paired.paired_t(np.zeros(4))[3] == 1.0 and paired.tost(np.zeros(4)) == 0.0
    assert paired.paired_t(np.full(4, 3.0))[3] == 0.0
    assert all(math.isnan(v) for v in paired.paired_t(np.array([1.0]))[1:])
    assert math.isnan(paired.detectable_difference(0.0, 10)) and paired.units_needed(0.0, 5.0) is None


def test_differences_pair_the_same_seed_on_each_task():
    x = np.array([[1.0, 2], [3, 4], [5, 6]])  # seeds 0, 1, 2
    y = np.array([[10.0, 20], [30, 40]])  # seeds 2, 0
    np.testing.assert_array_equal(paired.differences(x, [0, 1, 2], y, [2, 0]), [1 - 30, 2 - 40, 5 - 10, 6 - 20])


def _matrices(rng, effects: dict[str, float], seeds: int, tasks: int, sd: float, shared: float = 15.0):
    """Scores = a (task, seed) effect shared by every method (the checkpoint) + the method's effect + noise."""
    cell = rng.normal(50, shared, size=(seeds, tasks))
    return {m: cell + e + rng.normal(0, sd, size=cell.shape) for m, e in effects.items()}


def test_verdicts_ranks_and_power_on_a_synthetic_table_of_known_variance():
    rng = np.random.default_rng(3)
    mats = _matrices(rng, {"a": 20.0, "b": 0.0, "c": 0.2}, seeds=30, tasks=2, sd=4.0)
    seeds = {m: list(range(30)) for m in mats}
    pairs = {(p.method, p.versus): p for p in comparisons.compare(mats, seeds)}
    assert pairs[("a", "b")].verdict == "a > b" and pairs[("a", "c")].verdict == "a > c"
    assert pairs[("b", "c")].verdict.startswith("similar")
    assert comparisons.ranks(["a", "b", "c"], list(pairs.values())) == {"a": "1", "b": "=2", "c": "=2"}
    pw = comparisons.power_line(list(pairs.values()), n_tasks=2)
    # each difference has sd 4 sqrt(2); the pooled estimate lands near it, and so does the detectable difference
    assert pw["units"] == 60 and abs(pw["sd"] - 4 * math.sqrt(2)) < 1.0
    want = paired.detectable_difference(4 * math.sqrt(2), 60, 0.05 / 3)
    assert abs(pw["mdd"] - want) < 0.2 * want
    assert pw["seeds_for"][10.0] <= pw["seeds_for"][5.0]


def test_few_seeds_leave_a_difference_unresolved_and_say_how_many_would_resolve_it():
    rng = np.random.default_rng(0)
    mats = _matrices(rng, {"a": 6.0, "b": 0.0}, seeds=3, tasks=2, sd=12.0)
    (p,) = comparisons.compare(mats, {m: [0, 1, 2] for m in mats})
    assert p.verdict == "unresolved" and p.seeds_needed is not None and p.seeds_needed > 3
    assert p.mdd > abs(p.mean)
    one = comparisons.compare({"a": mats["a"][:1], "b": mats["b"]}, {"a": [0], "b": [0, 1, 2]})
    assert one == []  # one run per task: no test
    assert "nothing is tested" in comparisons.power_sentence(comparisons.power_line([], 2), 2)


def test_collapse_counts_falls_beyond_the_evaluation_noise():
    start = np.array([[40.0, 40.0], [40.0, 40.0]])
    se = np.full((2, 2), 100 * math.sqrt(0.4 * 0.6 / 50))  # 6.9 points: the noise of a 2-point change is 19.2
    final = np.array([[10.0, 30.0], [15.0, 39.0]])
    np.testing.assert_array_equal(comparisons.fell(start, final, se, se), [[True, False], [True, False]])
    assert not comparisons.fell(40.0, 30.0, math.nan, math.nan)


def test_score_se_is_binomial_on_success_and_scaled_return_noise_otherwise():
    rows = pd.DataFrame({
        "suite": ["m", "m", "g", "g", "g"], "task": ["t", "t", "h", "h", "h"],
        "normalized_score": [40.0, 10.0, 10.0, 30.0, 50.0], "success_rate": [0.4, 0.1, 0.0, 0.0, 0.0],
        "return_mean": [1.0, 2.0, 100.0, 200.0, 300.0], "return_std": [5.0, 5.0, 40.0, 40.0, 80.0],
        "eval_episodes": [50, 50, 16, 16, 16]})
    se = comparisons.score_se(rows)
    np.testing.assert_allclose(se[:2], [100 * math.sqrt(0.24 / 50), 100 * math.sqrt(0.09 / 50)])
    np.testing.assert_allclose(se[2:], [0.2 * 40 / 4, 0.2 * 40 / 4, 0.2 * 80 / 4])  # slope 0.2 point per return
