"""bench.stats against hand-computed values, and against rliable 1.2.0 where it computes the same thing."""

import numpy as np
import pytest

from bench import stats

# 4 runs x 3 tasks. Pooled and sorted: 0 10 20 30 40 50 60 70 80 90 100 120.
M = np.array([[0, 50, 100],
              [10, 60, 90],
              [20, 70, 120],
              [30, 80, 40]], dtype=float)
M_IQM = (30 + 40 + 50 + 60 + 70 + 80) / 6  # k = int(0.25 * 12) = 3 cut at each end -> 55
M_TASK_MEANS = [15.0, 65.0, 87.5]
M_MEAN = sum(M_TASK_MEANS) / 3  # 55.8333
M_MEDIAN = 65.0
M_OPT_GAP = 100 - (0 + 10 + 20 + 30 + 50 + 60 + 70 + 80 + 100 + 90 + 100 + 40) / 12  # 120 clipped to 100


def test_point_estimates_by_hand():
    assert stats.iqm(M) == pytest.approx(M_IQM)
    assert stats.mean(M) == pytest.approx(M_MEAN)
    assert stats.median(M) == pytest.approx(M_MEDIAN)
    assert stats.optimality_gap(M) == pytest.approx(M_OPT_GAP)
    assert stats.optimality_gap(M, gamma=50) == pytest.approx(50 - (0 + 10 + 20 + 30 + 40 + 50 * 7) / 12)


def test_iqm_cut_is_that_of_trim_mean():
    x = np.arange(10.0).reshape(5, 2)  # n = 10: int(2.5) = 2 cut at each end -> mean(2..7)
    assert stats.iqm(x) == pytest.approx(4.5)
    assert stats.iqm(np.array([[7.0]])) == 7.0


def test_metrics_accept_batch_axes():
    batch = np.stack([M, M + 1.0])
    np.testing.assert_allclose(stats.iqm(batch), [M_IQM, M_IQM + 1])
    np.testing.assert_allclose(stats.mean(batch), [M_MEAN, M_MEAN + 1])
    np.testing.assert_allclose(stats.median(batch), [M_MEDIAN, M_MEDIAN + 1])


@pytest.mark.parametrize("name", list(stats.METRICS))
def test_bootstrap_ci_reproducible_and_contains_point(name):
    a = stats.bootstrap(M, stats.METRICS[name], reps=500, seed=7)
    b = stats.bootstrap(M, stats.METRICS[name], reps=500, seed=7)
    assert [float(v) for v in a] == [float(v) for v in b]
    p, lo, hi = (float(v) for v in a)
    assert lo <= p <= hi and lo < hi
    other = stats.bootstrap(M, stats.METRICS[name], reps=500, seed=8)
    assert (float(other[1]), float(other[2])) != (lo, hi)


def test_bootstrap_does_not_depend_on_memory_chunks(monkeypatch):
    full = stats.bootstrap(M, stats.iqm, reps=300, seed=1)
    monkeypatch.setattr(stats, "_CHUNK", 50)  # 4 replicates per chunk
    chunked = stats.bootstrap(M, stats.iqm, reps=300, seed=1)
    assert [float(v) for v in full] == [float(v) for v in chunked]


@pytest.mark.parametrize("name", list(stats.METRICS))
def test_bootstrap_of_constant_matrix_is_degenerate(name):
    p, lo, hi = stats.bootstrap(np.full((5, 3), 42.0), stats.METRICS[name], reps=200, seed=0)
    expected = 58.0 if name == "optimality_gap" else 42.0
    assert float(p) == float(lo) == float(hi) == expected


def test_stratified_resampling_stays_within_tasks():
    # task 0 is all 0, task 1 all 100: any stratified replicate has mean exactly 50 (an unstratified one would not)
    x = np.array([[0.0, 100.0]] * 4)
    p, lo, hi = stats.bootstrap(x, stats.mean, reps=300, seed=0)
    assert float(p) == float(lo) == float(hi) == 50.0


def test_interval_estimates_unequal_runs_and_seed_streams():
    rng = np.random.default_rng(0)
    d = {"a": rng.uniform(0, 100, (5, 3)), "b": rng.uniform(0, 100, (3, 3))}
    est = stats.interval_estimates(d, reps=300, seed=0, label="g")
    assert set(est) == {"a", "b"} and set(est["a"]) == set(stats.METRICS)
    for m in est:
        for p, lo, hi in est[m].values():
            assert lo <= p <= hi
    # one method's intervals do not change when another method is added to the comparison
    more = stats.interval_estimates({**d, "c": rng.uniform(0, 100, (4, 3))}, reps=300, seed=0, label="g")
    assert more["a"] == est["a"]


def test_probability_of_improvement_by_hand():
    # per pair on one task: x=1 beats 0; x=2 ties 2, 2 (1/2 each) and beats 0; x=3 beats all -> 6 of 9
    x = np.array([[1.0], [2.0], [3.0]])
    y = np.array([[2.0], [2.0], [0.0]])
    assert stats.probability_of_improvement(x, y) == pytest.approx(6 / 9)
    assert stats.probability_of_improvement(y, x) == pytest.approx(3 / 9)
    # a second task of identical scores is all ties: 1/2; the average over tasks is (2/3 + 1/2) / 2
    x2, y2 = np.hstack([x, np.full((3, 1), 5.0)]), np.hstack([y, np.full((3, 1), 5.0)])
    assert stats.probability_of_improvement(x2, y2) == pytest.approx(7 / 12)
    # unequal run counts: 2 of x against 4 of y
    assert stats.probability_of_improvement(np.array([[1.0], [3.0]]),
                                            np.array([[0.0], [2.0], [3.0], [4.0]])) == pytest.approx(3.5 / 8)


def test_probability_of_improvement_ci_and_matrix():
    hi_x, lo_y = np.full((3, 2), 90.0) + np.arange(3)[:, None], np.full((4, 2), 10.0)
    assert stats.probability_of_improvement_ci(hi_x, lo_y, reps=200, seed=0) == (1.0, 1.0, 1.0)
    rng = np.random.default_rng(1)
    d = {"a": rng.normal(50, 10, (5, 3)), "b": rng.normal(55, 10, (4, 3)), "c": rng.normal(40, 10, (5, 3))}
    mat = stats.improvement_matrix(d, reps=300, seed=0)
    assert len(mat) == 6
    for (a, b), (p, lo, hi) in mat.items():
        assert 0 <= lo <= p <= hi <= 1
        q, qlo, qhi = mat[(b, a)]
        assert p + q == pytest.approx(1) and lo + qhi == pytest.approx(1) and hi + qlo == pytest.approx(1)
    assert mat == stats.improvement_matrix(d, reps=300, seed=0)
    with pytest.raises(ValueError, match="same tasks"):
        stats.probability_of_improvement_ci(d["a"], d["a"][:, :2])


def test_performance_profile_points():
    one_task = np.array([[10.0], [50.0], [90.0]])
    np.testing.assert_allclose(stats.performance_profile(one_task, [0, 50, 100]), [1, 1 / 3, 0])  # strictly > tau
    two = np.array([[10.0, 60.0], [50.0, 70.0], [90.0, 80.0]])
    np.testing.assert_allclose(stats.performance_profile(two, [0, 50, 65, 100]),
                               [1, (1 / 3 + 1) / 2, (1 / 3 + 2 / 3) / 2, 0])
    taus = np.linspace(0, 100, 11)
    p, lo, hi = stats.performance_profile_ci(two, taus, reps=300, seed=0)
    assert p.shape == lo.shape == hi.shape == (11,)
    assert np.all(lo <= p + 1e-12) and np.all(p <= hi + 1e-12) and np.all((0 <= lo) & (hi <= 1))
    assert np.all(np.diff(p) <= 0)
    assert p[0] == lo[0] == hi[0] == 1.0 and p[-1] == lo[-1] == hi[-1] == 0.0


def test_common_grid_and_interpolation_rule():
    xs = [np.array([0.0, 10.0, 20.0]), np.array([0.0, 12.0, 24.0])]
    grid = stats.common_grid(xs, n=5)
    np.testing.assert_allclose(grid, [0, 6, 12, 18, 24])
    y = stats.interpolate(xs[0], np.array([0.0, 50.0, 70.0]), grid)
    np.testing.assert_allclose(y, [0, 30, 54, 66, 70])  # piecewise linear, final score held after the last point
    assert stats.common_grid([np.array([5.0]), np.array([5.0])]).tolist() == [5.0]


def test_curve_ci_shapes():
    curves = np.stack([M * f for f in (0.0, 0.5, 1.0)])  # (G=3, R=4, T=3)
    p, lo, hi = stats.curve_ci(curves, stats.iqm, reps=200, seed=0)
    assert p.shape == lo.shape == hi.shape == (3,)
    np.testing.assert_allclose(p, [0, M_IQM / 2, M_IQM])
    assert lo[0] == hi[0] == 0.0 and np.all(lo <= p) and np.all(p <= hi)


def test_stream_seed_is_stable():
    assert stats.stream_seed(0, "a") == stats.stream_seed(0, "a") != stats.stream_seed(0, "b")
    assert 0 <= stats.stream_seed("x", 1, ("s", "b")) < 2**63


rliable = pytest.importorskip("rliable")


def test_agrees_with_rliable():
    from rliable import library as rly
    from rliable import metrics as rm

    rng = np.random.default_rng(3)
    x = rng.normal(50, 15, (6, 4))
    ref = {"iqm": rm.aggregate_iqm, "mean": rm.aggregate_mean, "median": rm.aggregate_median,
           "optimality_gap": lambda s: rm.aggregate_optimality_gap(s, 100)}
    for name, f in ref.items():
        assert float(stats.METRICS[name](M)) == pytest.approx(f(M))
        np.random.seed(0)  # rliable 1.2.0 resamples with numpy's global RNG
        point, ci = rly.get_interval_estimates({"a": x}, lambda s, f=f: np.array([f(s)]), reps=5000)
        p, lo, hi = stats.bootstrap(x, stats.METRICS[name], reps=5000, seed=0)
        width = ci["a"][1, 0] - ci["a"][0, 0]
        assert float(p) == pytest.approx(point["a"][0])
        assert abs(lo - ci["a"][0, 0]) < 0.05 * width and abs(hi - ci["a"][1, 0]) < 0.05 * width
    y = rng.normal(45, 15, (4, 4))
    y[:, 0] = x[:4, 0]  # a task with partly shared scores: ties
    assert stats.probability_of_improvement(x, y) == pytest.approx(rm.probability_of_improvement(x, y))
    same = x[:, :2]
    assert stats.probability_of_improvement(same, same) == pytest.approx(rm.probability_of_improvement(same, same))


def test_fast_iqm_replicates_equal_sorting_each_replicate():
    rng = np.random.default_rng(5)
    for shape in [(7, 5, 3), (4, 1), (3, 6, 1), (2, 9, 4)]:
        x = np.round(rng.uniform(0, 100, shape), 0)  # ties included
        idx = stats.stratified_indices(rng, shape[-2], shape[-1], 64)
        slow = np.moveaxis(stats.iqm(stats._resample(x, idx)), -1, 0)
        np.testing.assert_allclose(stats._iqm_replicates(x, idx), slow, rtol=0, atol=1e-9)
