"""Exported policies: every finished trial keeps its final policy (and the shared pretrained one),
`bench eval` reproduces the trial's final evaluation exactly, `load_policy` acts on raw observations,
and a damaged or tampered file gets one line and exit code 2, never unpickled."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from bench import load_policy
from bench import results as res
from bench.cli import main
from bench.integrity import CHECKSUM_KEY, content_sha256, verified
from bench.registry import METHODS


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """Every registered method, one smoke trial each on the toy bandit (Gaussian PPO also from scratch)."""
    results = tmp_path_factory.mktemp("export") / "r"
    argv = ["run", "--suite", "toy", "--tasks", "bandit", "--methods", "all", "--seeds", "1", "--budget", "smoke",
            "--scheduler", "serial", "--results", str(results)]
    assert main(argv) == 0
    return results


def _final_rows(results: Path):
    df = res.load(results)
    return df.sort_values("eval_index").groupby("trial_id").tail(1)


def test_every_trial_exports_a_content_hashed_policy_named_in_its_rows(sweep):
    rows = _final_rows(sweep)
    assert set(rows["method"]) == set(METHODS.names())
    for r in rows.itertuples():
        meta = json.loads(r.meta)
        for key in ("policy_file", "pretrained_policy_file"):
            path = sweep / meta[key]
            assert path.exists(), key
            assert path.stem.endswith(content_sha256(verified(torch.load(path, weights_only=True), path.name))[:12])
        blob = torch.load(sweep / meta["policy_file"], weights_only=True)
        assert blob["provenance"]["trial_id"] == r.trial_id and blob["provenance"]["method"] == r.method


@pytest.mark.parametrize("method", METHODS.names())
def test_bench_eval_reproduces_the_trials_final_evaluation(sweep, method, capfd):
    row = _final_rows(sweep).set_index("method").loc[method]
    path = sweep / json.loads(row.meta)["policy_file"]
    assert main(["eval", "--policy", str(path), "--json"]) == 0
    out = json.loads(capfd.readouterr().out)
    assert out["reproduces_trial"], out
    assert out["normalized_score"] == row.normalized_score and out["return_mean"] == row.return_mean


def test_the_pretrained_export_scores_what_the_trials_step_0_scored(sweep, capfd):
    df = res.load(sweep)
    start = df[(df.method == "grpo") & (df.eval_index == 0)].iloc[0]  # grpo evaluates with the harness's DDPM
    path = sweep / json.loads(start.meta)["pretrained_policy_file"]
    assert main(["eval", "--policy", str(path), "--episodes", str(int(start.eval_episodes)), "--seed", "0",
                 "--json"]) == 0
    assert json.loads(capfd.readouterr().out)["normalized_score"] == start.normalized_score


def test_load_policy_acts_on_raw_observations_with_history_and_chunks(sweep, monkeypatch):
    row = _final_rows(sweep).set_index("method").loc["dppo"]
    policy = load_policy(sweep / json.loads(row.meta)["policy_file"])
    obs_dim, act_dim = policy.env_spec.obs_dim, policy.env_spec.act_dim
    a = policy.act(np.zeros(obs_dim))
    assert a.shape == (act_dim,) and np.all(np.isfinite(a))
    policy.reset()
    assert policy.act(np.zeros((3, obs_dim))).shape == (3, act_dim)

    # the decision points and the stacked history LoadedPolicy feeds its network (To = 2, 2 steps a chunk)
    policy.reset()
    policy.env_spec = type(policy.env_spec)(**{**policy.env_spec.__dict__, "cond_steps": 2, "act_steps": 2})
    seen = []
    monkeypatch.setattr(policy, "act_chunk", lambda o: seen.append(o.clone()) or torch.zeros(len(o), 4, act_dim))
    monkeypatch.setattr(policy.normalizer, "obs", lambda x: x)
    frames = [np.full(obs_dim, float(k)) for k in range(1, 6)]
    for f in frames:
        policy.act(f)
    want = [np.concatenate([frames[i], frames[j]]) for i, j in ((0, 0), (0, 2), (2, 4))]
    assert [s[0].numpy().tolist() for s in seen] == [w.tolist() for w in want]


class _Payload:
    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


def test_a_damaged_or_tampered_policy_is_one_line_and_exit_2_and_never_unpickled(sweep, tmp_path, capfd):
    good = sweep / json.loads(_final_rows(sweep).iloc[0].meta)["policy_file"]
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    marker = tmp_path / "code-ran"
    _Payload.marker = str(marker)
    tampered = tmp_path / "tampered.pt"
    payload = torch.load(good, weights_only=True)
    payload["provenance"] = _Payload()
    torch.save(payload, tampered, pickle_protocol=pickle.DEFAULT_PROTOCOL)
    edited = tmp_path / good.name  # same name, one weight changed
    blob = torch.load(good, weights_only=True)
    first = next(iter(blob["weights"]))
    blob["weights"][first] = blob["weights"][first] + 1e-3
    torch.save(blob, edited)
    renamed = tmp_path / "policy.pt"  # the hash suffix gone: the checksum inside still catches the change
    torch.save(blob, renamed)
    no_sum = {k: v for k, v in blob.items() if k != CHECKSUM_KEY}
    torch.save(no_sum, edited)  # as if written before checksums, then edited: the name's hash catches it
    cases = [(truncated, "not a readable exported policy"), (tampered, "not a readable exported policy"),
             (tmp_path / "missing.pt", "no policy file"), (edited, "content hash in its name"),
             (renamed, "does not match the checksum written with it")]
    # edits that keep a valid checksum (recomputed by whoever edited): each is one line, never a traceback
    intact = verified(torch.load(good, weights_only=True), good.name)
    for i, change in enumerate([{"family": "gaussian"}, {"raw_spec": {**intact["raw_spec"], "extra": 1}},
                                {"dims": [1, 2, 3, 4]}, {"provenance": None}]):
        forged = {**intact, **change}
        torch.save({**forged, CHECKSUM_KEY: content_sha256(forged)}, tmp_path / f"forged{i}.pt")
        cases.append((tmp_path / f"forged{i}.pt", "not a valid exported policy"))
    for path, needle in cases:
        assert main(["eval", "--policy", str(path)]) == 2
        err = capfd.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], (path.name, err)
    assert not marker.exists(), "loading a policy must never run code from the file"


@pytest.mark.parametrize("method", ["dppo", "dsrl", "reinflow", "gaussian_ppo"])  # frozen net, steer, flow, Gaussian
def test_the_model_hub_folder_is_the_same_policy_read_without_pickle(sweep, method, monkeypatch, capfd):
    row = _final_rows(sweep).set_index("method").loc[method]
    file = sweep / json.loads(row.meta)["policy_file"]
    folder = file.with_suffix("")
    assert {p.name for p in folder.iterdir()} == {"config.json", "model.safetensors", "README.md"}
    assert f"{row.normalized_score:.2f}" in (folder / "README.md").read_text()  # the card's final score
    a = load_policy(file)

    def no_unpickling(*args, **kwargs):
        raise AssertionError("the folder must load without pickle")

    monkeypatch.setattr(torch, "load", no_unpickling)
    monkeypatch.setattr(pickle, "loads", no_unpickling)
    b = load_policy(folder)
    monkeypatch.undo()
    obs = np.random.default_rng(0).normal(size=(3, a.env_spec.obs_dim))
    a.seed(1), b.seed(1)
    for _ in range(2 * a.env_spec.act_steps):
        assert np.array_equal(a.act(obs), b.act(obs))
    assert main(["eval", "--policy", str(folder), "--json"]) == 0
    assert json.loads(capfd.readouterr().out)["reproduces_trial"]


def test_an_edited_model_hub_folder_is_one_line_and_exit_2(sweep, tmp_path, capfd):
    good = (sweep / json.loads(_final_rows(sweep).iloc[0].meta)["policy_file"]).with_suffix("")
    edited = tmp_path / good.name
    shutil.copytree(good, edited)
    config = json.loads((edited / "config.json").read_text())
    config["provenance"]["seed"] = 99
    (edited / "config.json").write_text(json.dumps(config))
    broken = tmp_path / "broken"
    shutil.copytree(good, broken)
    (broken / "model.safetensors").write_bytes(b"not safetensors")
    cases = ((edited, "does not match the checksum written with it"), (broken, "not a readable exported policy"))
    for path, needle in cases:
        assert main(["eval", "--policy", str(path)]) == 2
        err = capfd.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err


def test_metaworld_official_and_bench_protocols_agree(tmp_path, capfd):
    """A Meta-World policy under `metaworld.evaluation.evaluation` (one episode per goal of MT1(seed=0),
    shuffled) and under the harness's protocol (the same 50 goals in order): with a deterministic
    policy the success rates must agree within sampling error; the noisy scripted expert wrapped as an
    agent scores what its demonstrations did."""
    pytest.importorskip("metaworld")
    import math

    from metaworld.policies import ENV_POLICY_MAP

    from bench.evaluation import evaluate_policy, official_evaluate_policy
    from bench.pretrain import get_demos
    from bench.registry import SUITES
    from suites.metaworld import WORSE_OPERATOR

    results = tmp_path / "r"
    assert main(["run", "--suite", "metaworld", "--tasks", "reach-v3", "--methods", "gaussian_ppo", "--seeds", "1",
                 "--budget", "smoke", "--scheduler", "serial", "--results", str(results)]) == 0
    path = results / json.loads(_final_rows(results).iloc[0].meta)["policy_file"]
    # `bench eval` reproduces the trial in a process whose threads nobody pinned (torch's default here)
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    got = subprocess.run([sys.executable, "-m", "bench.cli", "eval", "--policy", str(path), "--json"], env=env,
                         capture_output=True, text=True, check=True)
    assert json.loads(got.stdout)["reproduces_trial"], got.stdout
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ours, official = evaluate_policy(path, episodes=50), official_evaluate_policy(path, episodes=50)
    assert not [w for w in caught if "passive_env_checker" in w.filename]  # gymnasium's checker stays quiet
    p = (ours["success_rate"] + official["success_rate"]) / 2
    assert abs(ours["success_rate"] - official["success_rate"]) <= 3 * math.sqrt(2 * p * (1 - p) / 50) + 1e-9
    assert main(["eval", "--policy", str(path), "--protocol", "official", "--episodes", "30"]) == 2
    assert "multiple of 50" in capfd.readouterr().err


    suite, task = SUITES.get("metaworld")(), "push-v3"
    rng, expert = np.random.default_rng(0), ENV_POLICY_MAP[task]()

    class NoisyExpert:
        def eval_action(self, obs):
            return np.clip(np.stack([expert.get_action(o) for o in obs]) + rng.normal(0, 0.3, (len(obs), 4)), -1, 1)

        def reset(self, mask):
            pass

    got = suite.official_evaluation(task, NoisyExpert(), 50, 0)["success_rate"]
    demos, _ = get_demos(suite, task, 50)
    share, _ = WORSE_OPERATOR[task]
    proficient = demos[round(share * len(demos)):]  # the first episodes are the worse operator's
    want = float(np.mean([d.success for d in proficient]))
    assert abs(got - want) <= 3 * math.sqrt(want * (1 - want) * (1 / 50 + 1 / len(proficient))) + 0.02, (got, want)


VIDEO_CASES = {"gym": "hopper", "metaworld": "reach-v3", "robosuite": "Lift"}


@pytest.mark.parametrize("suite_name", list(VIDEO_CASES))
def test_video_of_an_exported_policy_on_each_real_suite(suite_name, tmp_path):
    """`bench eval --video <results>/videos` writes one MP4 per episode with the frames it rendered (each a
    scene, and the scene changes), and `bench report` links it. A fresh process: MuJoCo picks its GL
    backend when first imported."""
    import subprocess
    import sys

    import imageio.v2 as imageio

    task = VIDEO_CASES[suite_name]
    results = tmp_path / "r"
    assert main(["run", "--suite", suite_name, "--tasks", task, "--methods", "gaussian_ppo", "--seeds", "1",
                 "--budget", "smoke", "--scheduler", "serial", "--results", str(results)]) == 0
    path = results / json.loads(_final_rows(results).iloc[0].meta)["policy_file"]
    out = subprocess.run([sys.executable, "-m", "bench.cli", "eval", "--policy", str(path), "--episodes", "2",
                          "--video", str(results / "videos"), "--video-episodes", "1", "--json"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    (video,) = json.loads(out.stdout)["videos"]
    assert Path(video["path"]).name == f"{suite_name}_{task}_episode0.mp4" and video["frames"] > 1
    with imageio.get_reader(video["path"]) as reader:
        frames = [np.asarray(f, dtype=np.int16) for f in reader]
    assert len(frames) == video["frames"] and frames[0].shape == (240, 320, 3)
    assert frames[0].std() > 10 and np.abs(frames[-1] - frames[0]).mean() > 0.5  # a scene, and it moves
    assert main(["report", "--results", str(results), "--out", str(tmp_path / "rep"), "--reps", "20"]) == 0
    assert f"videos/{suite_name}_{task}_episode0.mp4" in (tmp_path / "rep" / "leaderboard.html").read_text()
