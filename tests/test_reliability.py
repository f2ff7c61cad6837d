"""Sweeps survive kills, lost Ray nodes, failing trials and concurrent runs, with nothing lost."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest
import torch

from bench import results as res
from bench.cli import main as cli_main
from bench.config import get_budget
from bench.curves import CURVE_COLUMNS, CURVES_FILE, load_curves, run_name
from bench.registry import METHODS, SUITES
from bench.scheduler import build_grid, run_sweep
from bench.spec import VOLATILE_COLUMNS

REPO = Path(__file__).resolve().parent.parent
BENCH = [sys.executable, "-m", "bench.cli"]
SWEEP = ["run", "--suite", "toy", "--tasks", "reach", "--methods", "dppo,gaussian_ppo", "--seeds", "2",
         "--budget", "smoke", "--scheduler", "serial", "--log", "csv"]


def _env(cache: Path) -> dict:
    return {**os.environ, "DIFFRL_BENCH_CACHE": str(cache), "RAY_AUTH_MODE": "disabled",
            "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}


def _table(results: Path) -> pd.DataFrame:
    df = res.load(results)
    return df.drop(columns=list(VOLATILE_COLUMNS)).sort_values(["trial_id", "eval_index"]).reset_index(drop=True)


def _curves(results: Path) -> pd.DataFrame:
    """curves.parquet without its timing column; each trial's live CSV must hold the same rows."""
    df = load_curves(results).sort_values(["trial_id", "iteration"]).reset_index(drop=True)
    assert not df.duplicated(["trial_id", "iteration"]).any()
    for tid, rows in df.groupby("trial_id"):
        logged = pd.read_csv(results / "logs" / run_name(tid) / "curve.csv")
        want = rows.drop(columns=[c for c in CURVE_COLUMNS[:7]]).dropna(axis=1, how="all").reset_index(drop=True)
        pd.testing.assert_frame_equal(logged[list(want.columns)], want, check_dtype=False, rtol=1e-9)
    return df.drop(columns=["wall_s"])


@pytest.fixture(scope="module")
def reference_dir(tmp_path_factory):
    """The uninterrupted sweep, with its own cache."""
    root = tmp_path_factory.mktemp("reference")
    out = subprocess.run(BENCH + SWEEP + ["--results", str(root / "results")], env=_env(root / "cache"),
                         capture_output=True, text=True, timeout=300, cwd=REPO)
    assert out.returncode == 0, out.stderr
    return root / "results"


@pytest.fixture(scope="module")
def reference(reference_dir):
    return _table(reference_dir)


def _wait_for(cond, proc, timeout=120.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.01)
    return False


def _checkpoint_with_evals(results: Path, n: int) -> bool:
    for p in (results / ".checkpoints").glob("*.pt"):
        try:
            if len(torch.load(p, weights_only=False)["records"]) >= n:
                return True
        except Exception:
            pass
    return False


def _in_flight(ckpts: Path, n_evals: int) -> int:
    """Trials that are mid-training: a checkpoint without the final evaluation (a finished trial's
    checkpoint may linger until the driver has written its rows, so counting files races)."""
    n = 0
    for p in ckpts.glob("*.pt"):
        try:
            n += len(torch.load(p, weights_only=False)["records"]) < n_evals
        except Exception:
            pass
    return n


KILL_POINTS = {
    # fresh cache: the demos exist but the checkpoint does not yet -> killed while pretraining
    "pretraining": lambda r, c: any(c.glob("demos/**/*.npz")) and not any(c.glob("policies/**/*.pt")),
    "mid-trial": lambda r, c: _checkpoint_with_evals(r, 2),
    "writing-results": lambda r, c: (r / res.RESULTS_FILE).exists(),
}


@pytest.mark.parametrize("point", list(KILL_POINTS))
def test_sigkill_then_resume_equals_uninterrupted(point, reference, reference_dir, tmp_path):
    results, cache = tmp_path / "results", tmp_path / "cache"
    proc = subprocess.Popen(BENCH + SWEEP + ["--results", str(results)], env=_env(cache), cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    hit = _wait_for(lambda: KILL_POINTS[point](results, cache), proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert hit, f"the sweep ended before reaching the kill point {point!r}"
    before = res.load(results) if (results / res.RESULTS_FILE).exists() else None
    if before is not None:
        assert len(before) and before["trial_id"].nunique() < len(reference["trial_id"].unique())
    out = subprocess.run(BENCH + SWEEP + ["--results", str(results)], env=_env(cache), capture_output=True,
                         text=True, timeout=300, cwd=REPO)
    assert out.returncode == 0, out.stderr
    if point == "mid-trial":
        assert "resumed from its checkpoint" in out.stdout, out.stdout
    after = _table(results)
    pd.testing.assert_frame_equal(after, reference)
    assert not after.duplicated(["trial_id", "eval_index"]).any()
    pd.testing.assert_frame_equal(_curves(results), _curves(reference_dir))  # no iteration lost or logged twice
    assert not list((results / ".checkpoints").glob("*.pt")), "finished trials leave no checkpoints"


def test_concurrent_run_is_refused_and_first_completes(reference, tmp_path):
    results, cache = tmp_path / "results", tmp_path / "cache"
    first = subprocess.Popen(BENCH + SWEEP + ["--results", str(results)], env=_env(cache), cwd=REPO,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert _wait_for(lambda: (results / ".lock").exists(), first)
    second = subprocess.run(BENCH + SWEEP + ["--results", str(results)], env=_env(cache), capture_output=True,
                            text=True, timeout=120, cwd=REPO)
    assert second.returncode == 2
    assert "another bench run is writing" in second.stderr and len(second.stderr.strip().splitlines()) == 1
    assert first.wait(timeout=300) == 0, first.stderr.read()
    pd.testing.assert_frame_equal(_table(results), reference)


@pytest.fixture
def faulty_plugins(monkeypatch):
    """Register the faulty method and suite here and, via $DIFFRL_BENCH_PLUGINS, in Ray workers."""
    monkeypatch.setenv("DIFFRL_BENCH_PLUGINS", "tests.plugins.faulty")
    monkeypatch.setenv("PYTHONPATH", f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    import importlib

    import tests.plugins.faulty

    def unregister():
        for name in ("nan_ppo", "hungry_ppo"):
            METHODS._items.pop(name, None)
        SUITES._items.pop("toy_crash", None)

    unregister()
    importlib.reload(tests.plugins.faulty)  # registers again for each test that uses it
    yield
    unregister()


def test_nan_and_crashing_trials_are_isolated(faulty_plugins, tmp_path):
    logs = []
    grid = build_grid("toy", ["bandit"], ["gaussian_ppo", "nan_ppo"], 1, "smoke", {})
    grid += build_grid("toy_crash", ["bandit"], ["gaussian_ppo"], 1, "smoke", {})
    summary = run_sweep(grid, tmp_path, "ray", workers=2, log=logs.append)
    assert (summary.total, summary.ran, summary.failed) == (3, 3, 2)
    df = res.load(tmp_path)
    by = {(r.suite, r.method): r for r in df.groupby(["suite", "method"]).head(1).itertuples()}
    assert by[("toy", "gaussian_ppo")].status == "ok"
    assert by[("toy", "nan_ppo")].status == "failed" and "non-finite pg_loss" in by[("toy", "nan_ppo")].error
    crash = by[("toy_crash", "gaussian_ppo")]
    assert crash.status == "failed" and "worker lost 3 times" in crash.error and crash.attempts == 3
    assert len(df[(df.suite == "toy") & (df.method == "gaussian_ppo")]) == 3  # its evaluations are all there


def test_a_trial_over_its_memory_limit_is_a_failed_row_and_the_sweep_goes_on(faulty_plugins, tmp_path):
    grid = build_grid("toy", ["bandit"], ["hungry_ppo", "gaussian_ppo"], 1, "smoke", {}, memory_mb=2000)
    summary = run_sweep(grid, tmp_path, "ray", workers=2, log=lambda s: None)
    assert (summary.total, summary.ran, summary.failed) == (2, 2, 1)
    df = res.load(tmp_path)
    hungry, ok = df[df.method == "hungry_ppo"].iloc[0], df[df.method == "gaussian_ppo"]
    assert hungry.status == "failed" and hungry.attempts == 1
    assert hungry.error.startswith("MemoryLimitExceeded: the trial's process reached")
    assert "over its --memory-per-trial limit of 2,000 MB" in hungry.error
    assert (ok.status == "ok").all() and len(ok) == 3  # its evaluations are all there


def test_memory_limit_is_checked_before_anything_runs(tmp_path, capfd):
    from bench.cli import main

    for bad, needle in (("0", "positive number of MB"), ("1e9", "more than the Ray cluster offers")):
        rc = main(["run", "--suite", "toy", "--tasks", "bandit", "--methods", "dppo", "--seeds", "1", "--budget",
                   "smoke", "--results", str(tmp_path / "r"), "--memory-per-trial", bad])
        err = capfd.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "r" / res.RESULTS_FILE).exists()


WRITE_ERRORS = {errno.ENOSPC: ["no space left writing", "free space"],
                errno.EROFS: ["Read-only file system (errno 30) writing", "make the directory writable"],
                errno.EACCES: ["Permission denied (errno 13) writing", "make the directory writable"]}


@pytest.mark.parametrize("code", list(WRITE_ERRORS), ids=[errno.errorcode[c] for c in WRITE_ERRORS])
def test_a_failed_write_stops_the_sweep_with_one_line_and_loses_nothing(code, reference, tmp_path, capfd,
                                                                        monkeypatch):
    """The second results write hits a full disk, a read-only file system or a refused permission (simulated:
    as root, a directory's permissions do not stop a write, and a test cannot mount): the first trial's rows
    stay intact, no partial file is left, one error line and exit 1; once fixed, the same command completes
    the sweep."""
    from bench.cli import main

    real, calls = pd.DataFrame.to_parquet, []

    def to_parquet(self, path, *args, **kwargs):
        calls.append(path)
        if len(calls) == 4:  # each trial writes its curves, then its results: this is the 2nd results write
            Path(path).write_bytes(b"half a table")
            raise OSError(code, os.strerror(code))
        return real(self, path, *args, **kwargs)

    results = tmp_path / "results"
    monkeypatch.setattr(pd.DataFrame, "to_parquet", to_parquet)
    rc = main(SWEEP + ["--results", str(results)])
    errors = [line for line in capfd.readouterr().err.splitlines() if line.startswith("bench: error:")]
    assert rc == 1 and len(errors) == 1 and "rerun the same command" in errors[0], errors
    assert all(needle in errors[0] for needle in WRITE_ERRORS[code]), errors[0]
    assert res.load(results)["trial_id"].nunique() == 1
    assert sorted(p.name for p in results.iterdir() if p.is_file()) == [  # the curves' earlier generation kept
        ".lock", CURVES_FILE, CURVES_FILE + ".prev", res.RESULTS_FILE]
    monkeypatch.undo()
    assert main(SWEEP + ["--results", str(results)]) == 0
    pd.testing.assert_frame_equal(_table(results), reference)


def _pids_where(test) -> list[int]:
    """PIDs of the other processes whose /proc/PID directory passes `test` (one that vanishes or
    cannot be read while it is looked at does not)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != os.getpid():
            try:
                if test(d):
                    pids.append(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    return pids


def _children(pids: set[int]) -> list[int]:
    """PIDs whose parent is in `pids` (the 4th field of /proc/PID/stat)."""
    return _pids_where(lambda d: int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) in pids)


def _lose_node(cluster, node) -> None:
    """Lose `node` as a crashed machine does: its raylet and every worker it started die together.
    Removing only the raylet gives its workers up to a second to notice, and a trial near its end can
    finish and deliver its result in that time, so nothing would be retried."""
    raylets = {info.process.pid for info in node.all_processes["raylet"]}
    workers = _children(raylets)  # read before the raylet dies and its children are re-parented
    cluster.remove_node(node, allow_graceful=False)
    for pid in workers:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_lost_ray_node_mid_sweep_gives_identical_results(tmp_path):
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    # four times smoke's env steps, at smoke's eval interval: each trial stays mid-training for seconds
    # (smoke's own trials end in a fraction of a second once a worker is warm), so both nodes are
    # inside a trial at once long enough for the removal to land there
    smoke = get_budget("smoke")
    env_steps = 4 * smoke.env_steps
    grid = build_grid("toy", ["reach"], ["dppo", "gaussian_ppo"], 2, "smoke", {"budget.env_steps": str(env_steps)})
    run_sweep(grid, tmp_path / "serial", "serial", log=lambda s: None)
    os.environ["PYTHONPATH"] = f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    workers = [cluster.add_node(num_cpus=1) for _ in range(2)]
    try:
        ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
        cluster.wait_for_nodes()
        logs: list[str] = []
        n_evals = env_steps // smoke.eval_every + 1
        # A removal that lands just as the victim's trial finishes retries nothing (the trial's result
        # is already on its way), so the scenario gets up to three tries, each on a fresh node pair.
        for attempt in range(3):
            out, victim = tmp_path / f"ray{attempt}", workers[0]
            stop, removed = threading.Event(), threading.Event()

            def kill_a_node_once_running(out=out, victim=victim, stop=stop, removed=removed):
                while not stop.is_set():
                    if _in_flight(out / ".checkpoints", n_evals) >= 2:  # both nodes are inside a trial
                        _lose_node(cluster, victim)
                        removed.set()
                        return
                    time.sleep(0.05)

            t = threading.Thread(target=kill_a_node_once_running, daemon=True)
            t.start()
            summary = run_sweep(grid, out, "ray", log=logs.append)
            stop.set()
            t.join()
            assert summary.failed == 0, logs
            df = res.load(out)
            assert df["attempts"].max() <= 3
            pd.testing.assert_frame_equal(_table(out), _table(tmp_path / "serial"))
            if removed.is_set():
                workers[0] = cluster.add_node(num_cpus=1)
                cluster.wait_for_nodes()
            if removed.is_set() and df["attempts"].max() >= 2:
                break  # the lost node's trial was retried, recorded, and the table is unchanged
        else:
            pytest.fail("in three tries no removed node's trial was retried and recorded")
    finally:
        ray.shutdown()
        cluster.shutdown()


def test_a_signal_while_ray_starts_stops_the_sweep_before_any_trial(tmp_path, monkeypatch):
    """A Ctrl-C while Ray imports and starts (seconds) is not lost, even where code in there catches the
    KeyboardInterrupt: the sweep submits no trial, writes no row and says it was stopped."""
    import ray

    real_init, handler_before = ray.init, signal.getsignal(signal.SIGINT)

    def init_catching_the_interrupt(*args, **kwargs):
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)
        except KeyboardInterrupt:  # as a library's broad `except` would
            pass
        return real_init(*args, **kwargs)

    monkeypatch.setattr(ray, "init", init_catching_the_interrupt)
    grid = build_grid("toy", ["bandit"], ["gaussian_ppo"], 1, "smoke", {})
    summary = run_sweep(grid, tmp_path, "ray", workers=1, log=lambda s: None)
    assert summary.stopped_by == signal.SIGINT and summary.ran == 0 and summary.not_run == 1, summary
    assert not (tmp_path / res.RESULTS_FILE).exists()
    assert signal.getsignal(signal.SIGINT) == handler_before  # the sweep's handler is gone (CI may start with SIG_IGN)


def _processes_with_env(needle: str) -> list[int]:
    """PIDs whose environment contains `needle` (the test's private cache path): the sweep's Ray
    driver, raylet, GCS and workers all inherit it."""
    return _pids_where(lambda d: needle.encode() in (d / "environ").read_bytes())


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_stops_the_sweep_and_the_rerun_completes_it(sig, code, reference, tmp_path):
    """SIGINT / SIGTERM mid-sweep (Ray): the driver stops within seconds with 128 + signal, says how to
    resume, keeps finished rows, leaves no process behind; rerunning completes an identical table."""
    results, cache = tmp_path / "results", tmp_path / "cache"
    ray_sweep = [a for a in SWEEP if a not in ("--scheduler", "serial")] + ["--workers", "2"]
    proc = subprocess.Popen(BENCH + ray_sweep + ["--results", str(results)], env=_env(cache), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert _wait_for(lambda: _checkpoint_with_evals(results, 2), proc), "the sweep ended before a checkpoint"
    t0 = time.time()
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert time.time() - t0 < 20, "the sweep took too long to stop"
    assert proc.returncode == code, (out, err)
    assert f"stopped by {sig.name}" in out and "rerun the same command to resume" in out
    assert "Traceback" not in err and "SIGTERM received" not in err
    took = _gone_within(str(cache), 60)
    assert took is not None and took < 5, f"processes of the stopped sweep outlived it by {took} s"
    rerun = subprocess.run(BENCH + ray_sweep + ["--results", str(results)], env=_env(cache), capture_output=True,
                           text=True, timeout=300, cwd=REPO)
    assert rerun.returncode == 0, rerun.stderr
    pd.testing.assert_frame_equal(_table(results), reference)


def test_check_passes_a_sound_method_and_suite_and_names_what_a_faulty_method_breaks(faulty_plugins, capsys):
    assert cli_main(["check", "--suite", "toy"]) == 0
    assert cli_main(["check", "--method", "gaussian_ppo"]) == 0
    assert "5 of 5 checks passed" in capsys.readouterr().out
    assert cli_main(["check", "--method", "nan_ppo"]) == 1  # its losses turn NaN on the second iteration
    out = capsys.readouterr().out
    assert "FAILED  smoke trial on toy/" in out and "non-finite" in out.lower()
    assert cli_main(["check", "--method", "no_such_method"]) == 2


SIGTERM_AFTER_RAY_INIT = """
import os, signal, sys, time
import bench
import ray
real_init = ray.init
def init_then_sigterm(*args, **kwargs):
    out = real_init(*args, **kwargs)  # Ray's own SIGTERM handler is in place now
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(0.5)
    return out
ray.init = init_then_sigterm
from bench.cli import entry
entry()  # as the console script does
"""


def _gone_within(needle: str, seconds: float) -> float | None:
    """Seconds until no process with `needle` in its environment is left, or None past `seconds`."""
    t0 = time.time()
    while time.time() - t0 < seconds:
        if not _processes_with_env(needle):
            return time.time() - t0
        time.sleep(0.05)
    return None


def _ray_started(cache: Path) -> bool:
    """Ray's GCS server of the sweep (the first process ray.init starts) is running."""
    return bool(_pids_where(lambda d: str(cache).encode() in (d / "environ").read_bytes()
                            and b"gcs_server" in (d / "cmdline").read_bytes()))


@pytest.mark.parametrize("point", ["while Ray starts", "mid-trial"])
def test_no_ray_process_outlives_a_killed_sweep_by_more_than_a_few_seconds(point, tmp_path):
    """SIGKILL leaves the driver no chance to shut Ray down. While Ray starts, its own fate sharing ends its
    processes; mid-trial a worker used to run on for up to a minute, and the watchdog beside the local
    instance (bench.reaper) now ends the GCS, raylet and workers."""
    results, cache = tmp_path / "results", tmp_path / "cache"
    ray_sweep = [a for a in SWEEP if a not in ("--scheduler", "serial")] + ["--workers", "2"]
    proc = subprocess.Popen(BENCH + ray_sweep + ["--results", str(results)], env=_env(cache), cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ready = (lambda: _ray_started(cache)) if point == "while Ray starts" else (
        lambda: _checkpoint_with_evals(results, 2))
    assert _wait_for(ready, proc), f"the sweep ended before {point}"
    if point == "mid-trial":
        assert len(set(_processes_with_env(str(cache))) - {proc.pid}) >= 3, "Ray's GCS, raylet and workers"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    took = _gone_within(str(cache), 60)
    assert took is not None and took < 5, f"processes of the killed sweep outlived it by {took} s"


def test_a_sigterm_while_ray_starts_exits_143_with_the_usual_line_and_leaves_no_process(tmp_path):
    """ray.init installs a SIGTERM handler that used to exit the driver with status 15 and no message: the signal
    now stops the sweep as any stop does, before any trial, and Ray's processes go with it. (In a process of its
    own: after a SIGTERM, Ray's native signal handler leaves the process to abort later.)"""
    results, cache = tmp_path / "results", tmp_path / "cache"
    ray_sweep = [a for a in SWEEP if a not in ("--scheduler", "serial")] + ["--workers", "1"]
    proc = subprocess.run([sys.executable, "-c", SIGTERM_AFTER_RAY_INIT, *ray_sweep, "--results", str(results)],
                          env=_env(cache), cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 143, (proc.stdout, proc.stderr)
    assert "stopped by SIGTERM: 0 trials finished" in proc.stdout and "rerun the same command" in proc.stdout
    assert "Traceback" not in proc.stderr and not (results / res.RESULTS_FILE).exists()
    took = _gone_within(str(cache), 60)
    assert took is not None and took < 5, f"processes of the stopped sweep outlived it by {took} s"


def test_a_stop_while_rows_are_written_counts_only_what_is_on_disk(tmp_path, monkeypatch):
    """A second Ctrl-C as a trial's curves are written (the first already asked to stop) used to print '1 trials
    finished ... and saved' with no results table on disk."""
    import bench.scheduler as sched

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(sched, "write_curves", interrupted)
    grid = build_grid("toy", ["bandit"], ["gaussian_ppo"], 1, "smoke", {})
    summary = run_sweep(grid, tmp_path, "serial", log=lambda s: None)
    assert summary.stopped_by == signal.SIGINT and summary.ran == 0 and summary.not_run == 1, summary
    assert not (tmp_path / res.RESULTS_FILE).exists()
