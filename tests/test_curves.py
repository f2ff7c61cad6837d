"""Per-iteration curves: curves.parquet, the live CSV and TensorBoard loggers, the --log errors."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pandas as pd
import pytest

from bench import results as res
from bench.cli import main
from bench.curves import CURVE_COLUMNS, load_curves, run_name

SWEEP = ["run", "--suite", "toy", "--tasks", "bandit", "--methods", "dppo,grpo", "--seeds", "1", "--budget", "smoke",
         "--scheduler", "serial"]


def test_every_iteration_is_recorded_and_streamed_to_csv_and_tensorboard(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    results = tmp_path / "r"
    assert main(SWEEP + ["--results", str(results), "--log", "tensorboard,csv"]) == 0
    table, curves = res.load(results), load_curves(results)
    assert set(curves["trial_id"]) == set(table["trial_id"])
    for tid, rows in curves.groupby("trial_id"):
        last = table[table.trial_id == tid].sort_values("eval_index").iloc[-1]
        assert list(rows["iteration"]) == list(range(1, int(last.iteration) + 1))
        assert rows["env_steps"].is_monotonic_increasing and rows["env_steps"].iloc[-1] == last.env_steps
        assert rows["grad_steps"].iloc[-1] == last.grad_steps and rows["nfe"].iloc[-1] == last.nfe
        metrics = sorted(json.loads(last.metrics))
        assert metrics and set(metrics) <= set(rows.columns)

        run = results / "logs" / run_name(tid)
        logged = pd.read_csv(run / "curve.csv")
        want = rows.drop(columns=CURVE_COLUMNS[:7]).dropna(axis=1, how="all").reset_index(drop=True)
        pd.testing.assert_frame_equal(logged[list(want.columns)], want, check_dtype=False, rtol=1e-9)

        acc = EventAccumulator(str(run))
        acc.Reload()
        tags = set(acc.Tags()["scalars"])
        assert {f"train/{m}" for m in metrics} | {"progress/grad_steps", "eval/normalized_score"} <= tags
        assert [e.step for e in acc.Scalars(f"train/{metrics[0]}")] == list(rows["env_steps"])
        assert [e.step for e in acc.Scalars("eval/normalized_score")] == \
            list(table[table.trial_id == tid].sort_values("eval_index")["env_steps"])  # the pretrained one at 0 too
        assert any(t.startswith("config") for t in acc.Tags()["tensors"])  # the effective config as text


def test_log_errors_are_one_line(tmp_path, capfd, monkeypatch):
    for bad, needle in (("tensorbored", "unknown --log 'tensorbored'"),):
        assert main(SWEEP + ["--results", str(tmp_path / "r"), "--log", bad]) == 2
        err = capfd.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "wandb" else real(n, *a))
    assert main(SWEEP + ["--results", str(tmp_path / "r"), "--log", "csv,wandb"]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--log wandb needs the 'wandb' package" in err[0], err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("kind", ["csv"])
def test_curves_are_deterministic(tmp_path, kind):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(SWEEP + ["--results", str(a), "--log", kind]) == 0
    assert main(SWEEP + ["--results", str(b)]) == 0
    pd.testing.assert_frame_equal(load_curves(a).drop(columns="wall_s"), load_curves(b).drop(columns="wall_s"))


def test_metric_bands_are_median_and_quartiles_across_runs():
    import numpy as np

    from bench.diagnostics import metric_bands

    x = np.array([0.0, 10.0])
    runs = [(x, np.array([v, v])) for v in (1.0, 2.0, 3.0, 4.0, 100.0)]
    grid, med, lo, hi = metric_bands(runs)
    assert grid[0] == 0 and grid[-1] == 10
    assert np.all(med == 3.0) and np.all(lo == 2.0) and np.all(hi == 4.0)


def test_metric_runs_keep_every_reported_iteration():
    """A metric missing on some iterations (a warm-up, a degenerate iteration) still plots from the others;
    a trial that never reports it is left out."""
    import numpy as np

    from bench.diagnostics import metric_runs

    nan = float("nan")
    curves = pd.DataFrame({"trial_id": ["a"] * 3 + ["b"] * 3 + ["c"] * 2, "env_steps": [1, 2, 3, 1, 2, 3, 1, 2],
                           "pg_loss": [nan, 0.5, 0.25, 1.0, nan, 2.0, nan, nan]})
    runs = metric_runs(curves, "pg_loss")
    assert len(runs) == 2
    assert np.array_equal(runs[0][0], [2, 3]) and np.array_equal(runs[0][1], [0.5, 0.25])
    assert np.array_equal(runs[1][0], [1, 3]) and np.array_equal(runs[1][1], [1.0, 2.0])


def test_a_one_iteration_run_is_drawn_as_a_point():
    from bench.diagnostics import figure

    curves = pd.DataFrame({"trial_id": ["a", "b"], "task": ["t", "t"], "env_steps": [8, 8], "nfe": [1.0, 2.0],
                           "grad_steps": [3, 4], "pg_loss": [0.5, 0.7]})
    lines = [line for ax in figure(curves, "one iteration").axes for line in ax.lines]
    assert lines and all(line.get_marker() == "o" for line in lines)


def test_report_writes_a_diagnostics_page_per_suite_and_method(tmp_path, capfd):
    results, out = tmp_path / "r", tmp_path / "rep"
    assert main(SWEEP + ["--results", str(results)]) == 0
    capfd.readouterr()
    assert main(["report", "--results", str(results), "--out", str(out), "--reps", "50"]) == 0
    wrote = capfd.readouterr().out.strip().splitlines()[-1]
    assert wrote.startswith("wrote ") and all(str(out / f) in wrote for f in ("diagnostics.md", "diagnostics.html"))
    page = (out / "diagnostics.md").read_text()
    for method in ("dppo", "grpo"):
        assert f"## toy / smoke / {method}" in page
        assert (out / "figures" / f"diag_toy_smoke_{method}.png").stat().st_size > 1000
    assert "data:image/png;base64," in (out / "diagnostics.html").read_text()
    assert '<a href="diagnostics.html">' in (out / "leaderboard.html").read_text()  # linked from the first screen
    assert "(diagnostics.html)" in (out / "leaderboard.md").read_text()


def wandb_records(path: Path):
    """The protobuf records of a W&B offline run file (`run-<id>.wandb`): a LevelDB-style log of 32 KiB blocks
    after a 7-byte file header, each record FULL or split FIRST / MIDDLE / LAST behind a 7-byte header
    (crc32c, length, type)."""
    import struct

    from wandb.proto import wandb_internal_pb2 as pb

    data, block, pos, buf = path.read_bytes(), 32768, 7, b""
    assert data[:4] == b":W&B"
    while pos + 7 <= len(data):
        left = block - pos % block
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7]) if left >= 7 else (0, 0, 0)
        if kind == 0:  # a block's padding
            pos += left
            continue
        chunk, pos = data[pos + 7:pos + 7 + length], pos + 7 + length
        buf = chunk if kind in (1, 2) else buf + chunk
        if kind in (1, 4):
            record = pb.Record()
            record.ParseFromString(buf)
            yield record


def test_wandb_logs_the_config_every_curve_row_and_every_evaluation_offline(tmp_path, monkeypatch):
    """The real W&B client, offline: one run per trial named by its trial id, the effective config, every
    curve row at its env step and every evaluation (the pretrained one at env step 0), read back from the
    run's own file."""
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    results = tmp_path / "r"
    assert main(SWEEP[:6] + ["dppo"] + SWEEP[7:] + ["--results", str(results), "--log", "wandb"]) == 0
    (tid,) = set(res.load(results)["trial_id"])
    (run_file,) = (results / "logs").rglob("offline-run-*/run-*.wandb")
    records = list(wandb_records(run_file))
    (run,) = [r.run for r in records if r.WhichOneof("record_type") == "run"]
    assert run.display_name == run.run_id == run_name(tid)
    config = {u.key: json.loads(u.value_json) for u in run.config.update}
    assert config["config_hash"] == tid.split("/")[-1]
    rows = [{i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in r.history.item}
            for r in records if r.WhichOneof("record_type") == "history"]
    curve, table = load_curves(results), res.load(results)
    assert [r["_step"] for r in rows if any(k.startswith("train/") for k in r)] == list(curve["env_steps"])
    evals = [r for r in rows if "eval/normalized_score" in r]
    assert [r["_step"] for r in evals] == sorted(table["env_steps"]) and evals[0]["_step"] == 0
    assert [r["eval/normalized_score"] for r in evals] == \
        list(table.sort_values("eval_index")["normalized_score"])
    assert any(r.WhichOneof("record_type") == "exit" for r in records)  # finish() ended the run
