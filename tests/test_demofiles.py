"""Your own demonstrations in and out: a local Minari dataset or a robomimic HDF5 file replaces a task's
scripted demonstrations (`--set policy.demos=...`), checked against the task before any work and keyed by
content; `bench demos --export minari DIR` writes the harness's demonstrations as a dataset `minari` loads.
Every dataset here is written by the test itself."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import minari
import numpy as np
import pandas as pd
import pytest

from bench.cli import main
from bench.config import get_budget
from bench.data import Episode
from bench.demofiles import read_minari, read_robomimic, write_minari
from bench.pretrain import PolicySettings, PretrainConfig, demo_entry, get_demos
from bench.registry import SUITES
from bench.results import RESULTS_FILE

TOY = SUITES.get("toy")()


def toy_demos() -> list[Episode]:
    return get_demos(TOY, "bandit", 40)[0]


def cli(capfd, *argv):
    capfd.readouterr()  # what came before (demonstrations built for the test's own files) is not the command's
    rc = main([str(a) for a in argv])
    out, err = capfd.readouterr()
    return rc, out, err


def one_line_error(rc, err, *needles):
    lines = err.strip("\n").splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("bench: error: "), err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def same_episodes(a: list[Episode], b: list[Episode]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for name in ("observations", "actions", "rewards"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name), err_msg=name)
        assert (x.terminated, x.success) == (y.terminated, y.success)


def exported(tmp_path, episodes=None, name="mine-v0") -> Path:
    """A Minari dataset of `episodes` (default: the toy bandit's demos) -> its folder."""
    return write_minari(toy_demos() if episodes is None else episodes, tmp_path / "datasets", f"test/{name}", "test")


def test_the_export_is_a_dataset_minari_loads_and_reads_back_bit_for_bit(tmp_path, monkeypatch):
    demos = toy_demos()
    folder = exported(tmp_path)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    ds = minari.load_dataset("test/mine-v0")
    assert ds.total_episodes == len(demos) and ds.total_steps == sum(len(e) for e in demos)
    first = next(iter(ds.iterate_episodes()))
    np.testing.assert_array_equal(first.observations[:-1], demos[0].observations)
    np.testing.assert_array_equal(first.observations[-1], demos[0].final_observation)
    assert bool(first.terminations[-1]) == demos[0].terminated
    same_episodes(read_minari(folder / "data"), demos)
    same_episodes(read_minari(folder / "data"), read_minari(folder / "data"))


def test_bench_demos_export_writes_every_task(tmp_path, capfd):
    rc, out, err = cli(capfd, "demos", "--suite", "toy", "--tasks", "bandit", "--budget", "smoke",
                       "--export", "minari", tmp_path)
    assert rc == 0, err
    folder = tmp_path / "diffrl-bench" / "toy-bandit-smoke-v0"
    assert f"wrote {folder}" in out
    ds = minari.MinariDataset(folder / "data")
    assert ds.total_episodes == len(get_demos(TOY, "bandit", TOY.budget(get_budget("smoke")).demo_episodes)[0])
    rc, _, err = cli(capfd, "demos", "--suite", "toy", "--tasks", "bandit", "--budget", "smoke",
                     "--export", "minari", tmp_path)
    one_line_error(rc, err, "exists")  # never overwritten


def test_a_minari_file_replaces_the_demonstrations_keyed_by_content_not_path(tmp_path):
    folder = exported(tmp_path)
    cfg = PretrainConfig(demos=f"minari:{folder}")
    own_key = demo_entry(TOY, "bandit", 40)[1]
    prov, key, path = demo_entry(TOY, "bandit", 40, cfg)
    assert key != own_key and prov["source"] == "minari" and len(prov["sha256"]) == 64
    episodes, got_key = get_demos(TOY, "bandit", 40, cfg)
    assert got_key == key
    same_episodes(episodes, toy_demos())
    assert json.loads(path.with_suffix(".json").read_text())["path"] == str(folder / "data")
    moved = tmp_path / "elsewhere"
    shutil.copytree(folder, moved)
    assert demo_entry(TOY, "bandit", 40, PretrainConfig(demos=f"minari:{moved}"))[1] == key  # the path is not the key
    settings = PolicySettings(pretrain=cfg)
    assert settings.as_key()["pretrain"]["demos"]["sha256"] == prov["sha256"]
    assert settings.as_key() == PolicySettings(pretrain=replace(cfg, demos=f"minari:{moved}")).as_key()
    changed = toy_demos()[:-1]  # another content: another key and another config hash
    other = exported(tmp_path, changed, "fewer-v0")
    assert demo_entry(TOY, "bandit", 40, PretrainConfig(demos=f"minari:{other}"))[1] != key
    assert PolicySettings(pretrain=PretrainConfig(demos=f"minari:{other}")).as_key() != settings.as_key()
    assert "demos" not in PolicySettings().as_key()["pretrain"]  # the default keeps earlier keys


def test_a_trial_trains_on_the_file_and_its_row_says_so(tmp_path, capfd):
    folder = exported(tmp_path)
    res = tmp_path / "res"
    base = ["run", "--suite", "toy", "--tasks", "bandit", "--methods", "dppo", "--budget", "smoke", "--seeds", "1",
            "--scheduler", "serial"]
    rc, out, err = cli(capfd, *base, "--set", f"policy.demos=minari:{folder}", "--results", res)
    assert rc == 0, err
    table = pd.read_parquet(res / RESULTS_FILE)
    assert (table["status"] == "ok").all()
    assert set(table["variant"]) == {f"policy.demos=minari:{folder}"}
    meta = json.loads(table["meta"].iloc[0])
    assert meta["policy_settings"]["pretrain"]["demos"]["source"] == "minari"
    assert meta["pretrain"]["demo_key"] == demo_entry(TOY, "bandit", 40, PretrainConfig(demos=f"minari:{folder}"))[1]
    # the same demonstrations from the suite give the same start: the file carried them unchanged
    rc, _, err = cli(capfd, *base, "--results", tmp_path / "own")
    assert rc == 0, err
    own = pd.read_parquet(tmp_path / "own" / RESULTS_FILE)
    start = table.loc[table["env_steps"] == 0, "normalized_score"].to_numpy()
    assert np.array_equal(start, own.loc[own["env_steps"] == 0, "normalized_score"].to_numpy())


def test_the_dry_run_counts_the_files_episodes(tmp_path, capfd):
    folder = exported(tmp_path, toy_demos()[:33], "short-v0")
    rc, out, err = cli(capfd, "run", "--suite", "toy", "--tasks", "bandit", "--methods", "dppo,gaussian_ppo",
                       "--budget", "smoke", "--seeds", "1", "--set", f"policy.demos=minari:{folder}",
                       "--results", tmp_path / "res", "--dry-run", "--json")
    assert rc == 0, err
    plan = json.loads(out)
    assert {t["demo_episodes"] for t in plan["trials"]} == {33}
    assert {t["demos"] for t in plan["trials"]} == {f"minari:{folder}"}
    assert {p["demo_episodes"] for p in plan["pretraining"]} == {33}
    assert not (tmp_path / "res").exists()


def robomimic_file(path: Path, episodes: list[Episode], split: int) -> Path:
    """robomimic's layout: data/demo_N/{actions, rewards, dones, obs/<key>}, the observation split in two keys."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for i, e in enumerate(episodes):
            g = data.create_group(f"demo_{i}")
            g["actions"], g["rewards"] = e.actions, e.rewards
            dones = np.zeros(len(e))
            dones[-1] = float(e.success)
            g["dones"] = dones
            g["obs/first"], g["obs/rest"] = e.observations[:, :split], e.observations[:, split:]
    return path


def test_a_robomimic_file_reads_its_keys_in_order(tmp_path):
    demos = [replace(e, terminated=e.success) for e in toy_demos()]  # robomimic: done at success
    path = robomimic_file(tmp_path / "demo.hdf5", demos, 1)
    same_episodes(read_robomimic(path, ("first", "rest")), demos)
    swapped = read_robomimic(path, ("rest", "first"))
    assert not np.array_equal(swapped[0].observations, demos[0].observations)
    cfg = PretrainConfig(demos=f"robomimic:{path}", demo_obs_keys=("first", "rest"))
    same_episodes(get_demos(TOY, "bandit", 40, cfg)[0], demos)


def _bad_minari(tmp_path, case: str) -> str:
    demos = toy_demos()
    if case == "obs-dim":
        demos = [replace(e, observations=e.observations[:, :1], final_observation=e.final_observation[:1])
                 for e in demos]
        return f"minari:{exported(tmp_path, demos, 'obs-v0')}"
    if case == "act-range":
        demos = [replace(e, actions=e.actions * 3) for e in demos]
        return f"minari:{exported(tmp_path, demos, 'range-v0')}"
    if case == "nan":
        demos[3] = replace(demos[3], rewards=demos[3].rewards * np.nan)
        return f"minari:{exported(tmp_path, demos, 'nan-v0')}"
    if case == "not-a-dataset":
        (tmp_path / "empty").mkdir()
        return f"minari:{tmp_path / 'empty'}"
    if case == "missing":
        return f"minari:{tmp_path / 'nowhere'}"
    if case == "prefix":
        return f"d4rl:{tmp_path}"
    if case == "robomimic-key":
        return f"robomimic:{robomimic_file(tmp_path / 'd.hdf5', demos, 1)}"
    raise AssertionError(case)


BAD = {"obs-dim": ["episode 0", "observations of shape", "(T, 2)"],
       "act-range": ["[-1, 1]"],
       "nan": ["episode 3", "non-finite rewards"],
       "not-a-dataset": ["no Minari dataset"],
       "missing": ["does not exist"],
       "prefix": ["minari:PATH or robomimic:PATH"],
       "robomimic-key": ["observation keys"]}


@pytest.mark.parametrize("case", list(BAD))
def test_a_file_that_does_not_fit_the_task_is_one_line_before_any_work(tmp_path, capfd, case):
    demos = _bad_minari(tmp_path, case)
    res = tmp_path / "res"
    for dry in ([], ["--dry-run"]):
        rc, _, err = cli(capfd, "run", "--suite", "toy", "--tasks", "bandit", "--methods", "dppo", "--budget", "smoke",
                         "--seeds", "1", "--scheduler", "serial", "--set", f"policy.demos={demos}", "--results", res,
                         *dry)
        one_line_error(rc, err, *BAD[case])
        assert not res.exists()
    rc, _, err = cli(capfd, "demos", "--suite", "toy", "--tasks", "bandit", "--set", f"policy.demos={demos}")
    one_line_error(rc, err, *BAD[case])


def test_demonstrations_cached_before_final_observations_are_refused_for_export(tmp_path):
    demos = [replace(e, final_observation=None) for e in toy_demos()]
    with pytest.raises(Exception, match="final observations"):
        write_minari(demos, tmp_path, "test/old-v0", "test")
    assert not (tmp_path / "test").exists()


@pytest.mark.slow
def test_metaworld_demonstrations_round_trip_through_minari(tmp_path, capfd):
    """The real simulator end to end: Meta-World's smoke demonstrations out to Minari and back in."""
    pytest.importorskip("metaworld")
    rc, out, err = cli(capfd, "demos", "--suite", "metaworld", "--tasks", "reach-v3", "--budget", "smoke",
                       "--export", "minari", tmp_path)
    assert rc == 0, err
    suite = SUITES.get("metaworld")()
    n = suite.budget(get_budget("smoke")).demo_episodes
    own = get_demos(suite, "reach-v3", n)[0]
    back = get_demos(suite, "reach-v3", n, PretrainConfig(
        demos=f"minari:{tmp_path / 'diffrl-bench' / 'metaworld-reach-v3-smoke-v0'}"))[0]
    same_episodes(back, own)
    assert any(e.success for e in back)


@pytest.mark.slow
def test_robosuite_declares_robomimic_keys_that_rebuild_its_observation():
    pytest.importorskip("robosuite")
    from suites.robosuite import ROBOMIMIC_OBS_KEYS, RobosuiteGym, _flat

    suite = SUITES.get("robosuite")()
    for task in suite.default_tasks:
        env = RobosuiteGym(task, 20)
        env.reset(seed=0)
        env.step(np.full(7, 0.3))
        raw = env.raw
        parts = [raw["object-state"] if k == "object" else raw[k] for k in suite.robomimic_obs_keys(task)]
        np.testing.assert_array_equal(np.concatenate(parts), _flat(raw))
        assert suite.robomimic_obs_keys(task) == ROBOMIMIC_OBS_KEYS
        env.close()


def test_without_minari_installed_the_line_says_what_to_install(tmp_path, monkeypatch, capfd):
    folder = exported(tmp_path)
    monkeypatch.setitem(sys.modules, "minari", None)  # `import minari` raises ImportError
    monkeypatch.setattr("bench.pretrain._CHECKED", {})  # read afresh, not remembered from another test
    rc, _, err = cli(capfd, "demos", "--suite", "toy", "--tasks", "bandit", "--set", f"policy.demos=minari:{folder}")
    one_line_error(rc, err, "diffrl-bench[datasets]")
