"""Fault injection on every state file type: random bit flips and truncations must never load with changed values
(a flip either changes nothing the reader sees or is refused); corrupt tables name their last good copy;
corrupt checkpoints are discarded and their trial restarts with the same results; `bench verify` finds each."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from bench import integrity
from bench import results as res
from bench.cli import main
from bench.curves import CURVES_FILE, load_curves
from bench.errors import UserError
from bench.spec import TrialSpec
from bench.trial import run_trial

ROOT = Path(__file__).parents[1]
FLIPS = 300


def _flip(data: bytes, bit: int) -> bytes:
    b = bytearray(data)
    b[bit // 8] ^= 1 << (bit % 8)
    return bytes(b)


def _table() -> pd.DataFrame:
    return res.load(ROOT / "results/reference-toy-quick")


@pytest.mark.parametrize("kind", ["results", "curves"])
def test_no_bit_flip_in_a_table_loads_with_changed_values(tmp_path, kind):
    d = tmp_path / "r"
    d.mkdir()
    if kind == "results":
        want, path, read = _table(), d / res.RESULTS_FILE, res.load
        res.write(d, want)
    else:
        want = pd.read_parquet(ROOT / "results/reference-toy-quick/curves.parquet").head(400)
        path, read = d / CURVES_FILE, load_curves
        res.write_atomic(path, want)
    want = read(d)
    data = path.read_bytes()
    rng = np.random.default_rng(0)
    refused = silent = 0
    for bit in rng.choice(len(data) * 8, size=FLIPS, replace=False):
        path.write_bytes(_flip(data, int(bit)))
        try:
            got = read(d)
        except UserError as exc:
            assert "corrupt" in str(exc) or "damaged" in str(exc) or "not a results table" in str(exc), exc
            refused += 1
            continue
        pd.testing.assert_frame_equal(got, want)  # loaded: then with every value unchanged
        silent += 1
    assert refused > FLIPS // 2, (refused, silent)


def test_truncated_tables_are_refused_and_name_the_last_good_copy(tmp_path):
    d = tmp_path / "r"
    d.mkdir()
    df = _table()
    res.write(d, df.head(100))
    res.write(d, df)  # the first table is now results.parquet.prev
    path = d / res.RESULTS_FILE
    data = path.read_bytes()
    for n in (0, 4, len(data) // 3, len(data) - 1):
        path.write_bytes(data[:n])
        with pytest.raises(UserError, match=r"corrupt.*last good copy is .*results\.parquet\.prev"):
            res.load(d)
    (d / (res.RESULTS_FILE + integrity.PREVIOUS)).write_bytes(b"PAR1 junk")
    with pytest.raises(UserError, match="no good previous copy"):
        res.load(d)


def test_a_write_keeps_one_previous_generation_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "t.parquet"
    a, b = _table().head(10), _table().head(20)
    integrity.write_table(path, a)
    integrity.write_table(path, b)
    pd.testing.assert_frame_equal(integrity.read_table(path), b)
    pd.testing.assert_frame_equal(integrity.read_table(path.with_name("t.parquet.prev")), a)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.parquet", "t.parquet.prev"]


@pytest.mark.parametrize("bad,match", [
    ({"normalized_score": 2.6e10}, "normalized score"), ({"normalized_score": float("inf")}, "normalized score"),
    ({"success_rate": 7.0}, "success rate"), ({"seed": "zero"}, "column seed")])
def test_tables_out_of_range_or_of_the_wrong_kind_are_refused(tmp_path, bad, match):
    df = _table()
    for col, v in bad.items():
        if isinstance(v, str):
            df[col] = df[col].astype(str)
        else:
            df.loc[df.index[3], col] = v
    res.write(tmp_path, df)  # a correct checksum over wrong values: the schema check catches them
    with pytest.raises(UserError, match=match):
        res.load(tmp_path)
    res.write(tmp_path, _table().drop(columns=["trial_id"]))
    with pytest.raises(UserError, match="lacks column"):
        res.load(tmp_path)
    res.write(tmp_path, _table().assign(surprise=1))
    with pytest.raises(UserError, match="surprise"):
        res.load(tmp_path)


def test_no_bit_flip_in_a_tensor_file_loads_with_changed_values(tmp_path):
    path = tmp_path / "state.pt"
    blob = {"w": torch.randn(64, 8, generator=torch.Generator().manual_seed(0)), "step": 12, "name": "x"}
    integrity.save_tensors(path, blob)
    data = path.read_bytes()
    rng = np.random.default_rng(1)
    refused = 0
    for bit in rng.choice(len(data) * 8, size=FLIPS, replace=False):
        path.write_bytes(_flip(data, int(bit)))
        try:
            got = integrity.load_tensors(path, require=True)
        except Exception:
            refused += 1
            continue
        assert torch.equal(got["w"], blob["w"]) and got["step"] == 12 and got["name"] == "x"
    assert refused > FLIPS // 2


def _without_timing(records):
    drop = {"wall_s", "eval_s", "pretrain_s"}
    return [{k: v for k, v in r.items() if k not in drop} for r in records]


def test_a_damaged_checkpoint_is_discarded_and_its_trial_restarts_to_the_same_rows(tmp_path, monkeypatch, capfd):
    monkeypatch.setenv("DIFFRL_BENCH_CACHE", str(tmp_path / "cache"))
    spec = TrialSpec("toy", "reach", "dppo", 0, "smoke", checkpoint_dir=str(tmp_path / "ckpt"))
    first = run_trial(spec)
    assert first.ok, first.error
    ckpt = next((tmp_path / "ckpt").glob("*.pt"))
    state = torch.load(ckpt, weights_only=True)
    state["wall_s"] = state["wall_s"] * 2 + 1  # one changed value, the checksum left as it was
    torch.save(state, ckpt)
    capfd.readouterr()
    again = run_trial(spec)
    assert again.ok, again.error
    assert "checkpoint was discarded" in capfd.readouterr().err
    assert "differs from the checksum" in again.meta["checkpoint_discarded"]
    assert again.resumed_at is None and _without_timing(again.records) == _without_timing(first.records)
    assert (tmp_path / "ckpt" / (ckpt.name + ".discarded")).exists()


def test_bench_verify_finds_every_damaged_file(tmp_path, monkeypatch, capfd):
    monkeypatch.setenv("DIFFRL_BENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("RAY_AUTH_MODE", "disabled")
    results = tmp_path / "r"
    assert main(["run", "--suite", "toy", "--tasks", "reach", "--methods", "dppo", "--seeds", "1", "--budget", "smoke",
                 "--scheduler", "serial", "--results", str(results)]) == 0
    capfd.readouterr()
    assert main(["verify", "--results", str(results), "--cache"]) == 0
    out = capfd.readouterr().out
    assert "CORRUPT" not in out and "0 corrupt" in out and "unchecked" in out.splitlines()[-1]
    assert all(line.startswith("ok ") for line in out.splitlines()[:-1]), out
    victims = [results / res.RESULTS_FILE, next((results / "policies").glob("*.pt")),
               next((tmp_path / "cache" / "policies").rglob("*.pt"))]
    for victim in victims:
        good = victim.read_bytes()
        victim.write_bytes(good[: len(good) // 2])
        assert main(["verify", "--results", str(results), "--cache"]) == 1
        bad = [line for line in capfd.readouterr().out.splitlines() if line.startswith("CORRUPT")]
        assert len(bad) == 1 and str(victim) in bad[0]
        victim.write_bytes(good)
    assert main(["verify", "--results", str(tmp_path / "nowhere")]) == 2


def test_names_from_data_never_leave_their_directory(tmp_path):
    """A method named with `/` and `../` in the tables: every figure, the diagnostics page and its figures land
    under --out."""
    from bench.names import safe_name
    from bench.report import generate

    assert safe_name("../../etc/x") == "_.._etc_x" and safe_name("..") == "_" and "/" not in safe_name("a/b")
    src = ROOT / "results/reference-toy-quick"
    d = tmp_path / "r"
    d.mkdir()
    hostile = "../../escape/dppo"
    for name, read in ((res.RESULTS_FILE, res.load), (CURVES_FILE, load_curves)):
        df = read(src)
        df = df[df["method"].isin(["dppo", "grpo"])].copy()
        df["method"] = df["method"].replace({"dppo": hostile})
        res.write_atomic(d / name, df)
    out = tmp_path / "deep" / "out"
    generate(d, out, reps=20)
    written = {p for p in tmp_path.rglob("*") if p.is_file()}
    assert written and all(out in p.parents or d in p.parents for p in written), sorted(map(str, written))
    assert any("escape" in p.name for p in (out / "figures").iterdir())  # the method's figures, under out
