"""Sweeps end to end on toy smoke: the serial scheduler writes the results table, resumes, reproduces
itself, records failures without stopping; the report renders it; Ray agrees with serial."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import re

import pandas as pd
import pytest

import bench.scheduler
from bench.cli import main
from bench.config import get_budget
from bench.registry import METHODS, SUITES, register_method
from bench.results import RESULTS_FILE
from bench.spec import TIMING_COLUMNS, VOLATILE_COLUMNS
from bench.trial import TrialSpec, config_hash

REQUIRED = ["suite", "task", "method", "seed", "budget", "config_hash", "env_steps", "wall_s", "return_mean",
            "success_rate", "normalized_score", "status"]
TOY_TASKS = list(SUITES.get("toy").tasks)
SMOKE_STEPS = SUITES.get("toy")().budget(get_budget("smoke")).env_steps


@pytest.fixture(scope="module", autouse=True)
def fixed_git_revision():
    """Other engineers commit while tests run: pin the revision written into the table's metadata."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(bench.scheduler, "git_revision", lambda: "test-rev")
        yield


def bench_cli(*argv) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue()


def run_cmd(results, *extra):
    return bench_cli("run", "--suite", "toy", "--methods", "gaussian_ppo", "--seeds", "2", "--budget", "smoke",
                     "--scheduler", "serial", "--results", results, *extra)


def read(results) -> pd.DataFrame:
    return pd.read_parquet(results / RESULTS_FILE)


def untimed(df: pd.DataFrame, drop=TIMING_COLUMNS) -> pd.DataFrame:
    return df.drop(columns=list(drop)).reset_index(drop=True)


def assert_same_table(a: pd.DataFrame, b: pd.DataFrame, drop=TIMING_COLUMNS) -> None:
    a, b = untimed(a, drop), untimed(b, drop)
    assert list(a.columns) == list(b.columns) and len(a) == len(b), (list(a.columns), list(b.columns), len(a), len(b))
    differ = [c for c in a.columns if not a[c].equals(b[c])]
    assert not differ, {c: (a[c].tolist(), b[c].tolist()) for c in differ}
    pd.testing.assert_frame_equal(a, b)


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    results = tmp_path_factory.mktemp("serial")
    rc, out = run_cmd(results)
    assert rc == 0, out
    return results, read(results), out


def test_serial_table(serial):
    results, df, out = serial
    n_trials = len(TOY_TASKS) * 2
    assert f"{n_trials} to run" in out and f"done: {n_trials} ran, 0 failed" in out
    assert set(REQUIRED) <= set(df.columns)
    assert set(TIMING_COLUMNS) <= set(df.columns)
    assert (df["status"] == "ok").all() and (df["error"] == "").all()
    assert set(df["suite"]) == {"toy"} and set(df["method"]) == {"gaussian_ppo"} and set(df["budget"]) == {"smoke"}
    trials = df.groupby(["task", "seed"])
    assert sorted(trials.groups) == sorted((t, s) for t in TOY_TASKS for s in range(2))
    assert not df.duplicated(["trial_id", "eval_index"]).any()
    for (task, seed), g in trials:
        g = g.sort_values("eval_index")
        assert g["eval_index"].tolist() == list(range(len(g))) and len(g) >= 2
        assert g["env_steps"].iloc[0] == 0 and g["env_steps"].iloc[-1] >= SMOKE_STEPS
        assert g["config_hash"].nunique() == 1
        assert g["config_hash"].iloc[0] == config_hash(TrialSpec("toy", task, "gaussian_ppo", int(seed), "smoke"))
        assert g[["return_mean", "success_rate", "normalized_score", "wall_s"]].notna().all().all()
    assert df["wall_s"].gt(0).all()
    assert not list(results.glob(".*.tmp"))


def test_each_trial_line_and_the_closing_table_carry_start_and_final_scores(serial):
    _, df, out = serial
    ends = df.sort_values("eval_index").groupby("trial_id")["normalized_score"].agg(["first", "last"])
    for task in TOY_TASKS:
        for seed in range(2):
            tid = df[(df.task == task) & (df.seed == seed)]["trial_id"].iloc[0]
            start, final = ends.loc[tid]
            assert re.search(rf"toy/{task}/gaussian_ppo/seed{seed} ok, score {start:.1f} -> {final:.1f} ", out), out
        g = ends.loc[df[df.task == task]["trial_id"].unique()]
        row = next(line for line in out.splitlines() if line.startswith(f"  toy/{task} "))
        assert f"{g['first'].mean():5.1f} -> {g['last'].mean():5.1f}" in row and "2 seeds" in row


def test_a_running_trial_prints_its_progress(tmp_path, monkeypatch, capfd):
    """At most every PROGRESS_EVERY_S (30 s; 0 here): env steps, iteration, training return, the latest evaluation."""
    import bench.trial

    monkeypatch.setattr(bench.trial, "PROGRESS_EVERY_S", 0.0)
    assert main(["run", "--suite", "toy", "--tasks", "bandit", "--methods", "dppo", "--seeds", "1", "--budget",
                 "smoke", "--scheduler", "serial", "--results", str(tmp_path / "r")]) == 0
    lines = [x for x in capfd.readouterr().err.splitlines() if x.startswith("bench: toy/bandit/dppo/seed0: ")]
    assert lines, "no progress line"
    assert re.search(rf"/{SMOKE_STEPS:,} env steps, \d+ s, ~\d+ s left; iteration 1/\S+, training return \S+, "
                     r"success \S+, latest evaluation \S+ at env step 0$", lines[0]), lines[0]


def test_rerun_runs_nothing(serial):
    results, df, _ = serial
    before = (results / RESULTS_FILE).read_bytes()
    rc, out = run_cmd(results)
    assert rc == 0
    assert "0 to run" in out and "done: 0 ran, 0 failed" in out
    assert (results / RESULTS_FILE).read_bytes() == before


def test_delete_and_rerun_is_identical(serial):
    results, df, _ = serial
    (results / RESULTS_FILE).unlink()
    rc, out = run_cmd(results)
    assert rc == 0 and f"{len(TOY_TASKS) * 2} to run" in out
    again = read(results)
    assert list(again.columns) == list(df.columns)
    assert_same_table(again, df)


class _Boom(RuntimeError):
    pass


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    """A sweep where one method raises in train_iteration: recorded as failed, the other runs."""
    base = METHODS.get("gaussian_ppo")

    class FailingMethod(base):
        def train_iteration(self):
            raise _Boom("deliberate failure from the test suite")

    METHODS.names()  # load the built-in methods first
    register_method("failing_method_for_tests")(FailingMethod)
    try:
        results = tmp_path_factory.mktemp("mixed")
        args = ("run", "--suite", "toy", "--tasks", "bandit", "--methods", "gaussian_ppo,failing_method_for_tests",
                "--seeds", "1", "--budget", "smoke", "--scheduler", "serial", "--results", results)
        rc, out = bench_cli(*args)
        first = read(results)
        rc2, out2 = bench_cli(*args)  # failed trials are retried, finished ones are not
    finally:
        METHODS._items.pop("failing_method_for_tests", None)
    assert "failing_method_for_tests" not in METHODS.names()
    return results, (rc, out, first), (rc2, out2, read(results))


def test_failed_trial_recorded(mixed):
    _, (rc, out, df), (rc2, out2, df2) = mixed
    assert rc == 1 and "done: 2 ran, 1 failed" in out  # exit status 1: some trial failed
    assert "FAILED: _Boom: deliberate failure" in out and "failed: toy/bandit/failing_method_for_tests/seed0" in out
    bad = df[df["method"] == "failing_method_for_tests"]
    good = df[df["method"] == "gaussian_ppo"]
    assert len(bad) == 1 and bad["status"].iloc[0] == "failed" and bad["eval_index"].iloc[0] == -1
    err = bad["error"].iloc[0]
    assert err.startswith("_Boom: deliberate failure from the test suite") and "Traceback" in err
    assert len(good) >= 2 and (good["status"] == "ok").all() and (good["error"] == "").all()
    assert good["env_steps"].max() >= SMOKE_STEPS
    assert rc2 == 1 and "1 already done, 1 to run" in out2 and "done: 1 ran, 1 failed" in out2
    assert_same_table(df2[df2["status"] == "ok"], good)
    assert (df2["method"] == "failing_method_for_tests").sum() == 1  # the retry replaced the old row


def test_report(mixed, tmp_path):
    """Only what any leaderboard layout must show: both files, the ok method, the failed trial with its
    one-line error, and figures embedded as base64 PNGs (no external resources)."""
    results = mixed[0]
    out = tmp_path / "report"
    rc, text = bench_cli("report", "--results", results, "--out", out)
    assert rc == 0 and "leaderboard.md" in text and "leaderboard.html" in text
    md = (out / "leaderboard.md").read_text()
    page = (out / "leaderboard.html").read_text()
    for doc in (md, page):
        assert "gaussian_ppo" in doc
        assert "failing_method_for_tests" in doc and "deliberate failure from the test suite" in doc
        assert "Traceback" not in doc  # one line per failure, not the stack
    srcs = re.findall(r"""\bsrc=["']([^"']*)["']""", page)
    assert srcs and all(s.startswith("data:") for s in srcs), "leaderboard.html must be self-contained"
    pngs = [s for s in srcs if s.startswith("data:image/png;base64,")]
    assert pngs
    for s in pngs:
        assert base64.b64decode(s.split(",", 1)[1], validate=True).startswith(b"\x89PNG\r\n\x1a\n")
    assert not re.search(r"""<link[^>]+href=["']https?:""", page)


@pytest.mark.slow
def test_ray_matches_serial(serial, tmp_path):
    import ray

    _, df, _ = serial
    try:
        rc, out = bench_cli("run", "--suite", "toy", "--tasks", "bandit", "--methods", "gaussian_ppo",
                            "--seeds", "2", "--budget", "smoke", "--scheduler", "ray", "--workers", "2",
                            "--results", tmp_path)
    finally:
        if ray.is_initialized():
            ray.shutdown()
    assert rc == 0 and "2 to run (ray)" in out and "done: 2 ran, 0 failed" in out
    ray_df = read(tmp_path)
    # a Ray worker lost under load is retried: the attempts column may then differ, nothing else
    assert_same_table(ray_df, df[df["task"] == "bandit"], drop=VOLATILE_COLUMNS)
    assert not ray.is_initialized()


def test_the_dry_run_estimate_of_a_smoke_trial_is_within_2x_of_its_time(tmp_path, capfd):
    """After one smoke sweep, the plan of the next seed estimates its trials from that budget's measured speed
    (a smoke trial is mostly start-up and evaluation, which a quick trial's speed would leave out)."""
    results = tmp_path / "r"
    base = ["run", "--suite", "toy", "--tasks", "bandit", "--methods", "dppo", "--budget", "smoke", "--scheduler",
            "serial", "--results", str(results)]
    assert main(base + ["--seeds", "1"]) == 0
    capfd.readouterr()
    assert main(base + ["--seeds", "2", "--dry-run", "--json"]) == 0
    est = {t["seed"]: t["estimated_s"] for t in json.loads(capfd.readouterr().out)["trials"]}
    assert main(base + ["--seeds", "2"]) == 0
    df = read(results)
    took = df[(df.seed == 1)].sort_values("eval_index")["wall_s"].iloc[-1] - \
        df[(df.seed == 1)]["pretrain_s"].fillna(0).iloc[0]
    assert took / 2 <= est[1] <= took * 2, (est[1], took)


def _schedule_by_steps(env_steps: int, per_iteration: int, eval_every: int) -> tuple[int, int]:
    """The trial loop's own rule, step by step: evaluate after the iteration that crosses next_eval, and at the end."""
    from bench.trial import next_eval_after

    iterations = max(1, -(-env_steps // per_iteration))
    points, steps, next_eval = 1, 0, eval_every
    for _ in range(iterations):
        steps = min(steps + per_iteration, env_steps)
        if steps >= next_eval or steps >= env_steps:
            points += 1
            next_eval = next_eval_after(steps, next_eval, eval_every)
    return iterations, points


@pytest.mark.fast
def test_the_closed_form_schedule_is_the_trial_loops_and_answers_at_once():
    import random

    from bench.plan import schedule

    rng = random.Random(0)
    cases = [(1536, 128, 768), (80_000, 512, 40_000), (200_000, 1024, 40_000), (100, 7, 1), (5, 10, 3), (10, 10, 10)]
    cases += [(rng.randint(1, 50_000), rng.randint(1, 3_000), rng.randint(1, 20_000)) for _ in range(3_000)]
    for c in cases:
        assert schedule(*c) == _schedule_by_steps(*c), c
    assert schedule(10**10, 16, 200_000) == (625_000_000, 50_001)  # step by step, this would not end
