"""The command line: `bench list`, and the bad-input catalog. Every user error is exactly one line on
stderr, exit code 2, and leaves the results directory without a (new or changed) results file."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import torch

from bench import RESULTS_SCHEMA_VERSION
from bench.cli import main
from bench.config import BUDGETS
from bench.registry import METHODS, SUITES
from bench.results import COLUMNS, RESULTS_FILE
from bench.trial import TrialSpec, config_hash, run_trial

BENCH = Path(sys.executable).with_name("bench")
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")


def cli(capfd, *argv: str):
    rc = main([str(a) for a in argv])
    out, err = capfd.readouterr()
    return rc, out, err


def assert_user_error(rc, err, *needles):
    lines = err.strip("\n").splitlines()
    assert rc == 2, err
    assert len(lines) == 1, f"expected one stderr line, got:\n{err}"
    assert lines[0].startswith("bench: error: ")
    for n in needles:
        assert n in lines[0], f"{n!r} not in {lines[0]!r}"


# ---------------------------------------------------------------------------------------------
# bench list


def test_list_text(capfd):
    rc, out, err = cli(capfd, "list")
    assert rc == 0 and not err
    for name in SUITES.names() + METHODS.names() + list(BUDGETS):
        assert name in out
    for name in SUITES.names():
        for task in SUITES.get(name).tasks:
            assert task in out
    quick = next(line for line in out.splitlines() if line.strip().startswith("quick"))
    for name in SUITES.names():  # each suite's own scaling of the budget, not the unscaled one
        eff = SUITES.get(name)().budget(BUDGETS["quick"])
        assert f"{name} {eff.env_steps:,} / {eff.eval_every:,}" in quick


def test_list_json(capfd):
    rc, out, err = cli(capfd, "list", "--json")
    assert rc == 0 and not err
    data = json.loads(out)
    assert set(data) == {"suites", "methods", "budgets"}
    assert sorted(data["suites"]) == SUITES.names() and sorted(data["methods"]) == METHODS.names()
    assert list(data["budgets"]) == list(BUDGETS)
    for name, b in BUDGETS.items():
        assert data["budgets"][name]["env_steps"] == b.env_steps and data["budgets"][name]["seeds"] == b.seeds
    for name, s in data["suites"].items():
        assert s["tasks"] == list(SUITES.get(name).tasks) and set(s["default_tasks"]) <= set(s["tasks"])
    for name, m in data["methods"].items():
        assert m["policy_family"] == METHODS.get(name).policy_family and isinstance(m["config"], dict)
    samplers = {name: m["eval_sampler"] for name, m in data["methods"].items()}
    assert samplers["neighbor_grpo"] == samplers["mix_grpo"] == "ode" and samplers["dppo"] == "ddpm"
    assert samplers["gaussian_ppo"] == "gaussian-mean"


def test_console_script_list_json():
    proc = subprocess.run([str(BENCH), "list", "--json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert sorted(json.loads(proc.stdout)["methods"]) == METHODS.names()


def test_console_script_user_error(tmp_path):
    res = tmp_path / "res"
    proc = subprocess.run([str(BENCH), "run", "--suite", "toyy", "--methods", "gaussian_ppo", "--results", str(res)],
                          capture_output=True, text=True, timeout=120)
    assert_user_error(proc.returncode, proc.stderr, "unknown suite 'toyy'", "Did you mean 'toy'?")
    assert not res.exists()


# ---------------------------------------------------------------------------------------------
# bad input to `bench run`

BASE = ["--suite", "toy", "--methods", "gaussian_ppo", "--budget", "smoke", "--seeds", "1", "--scheduler", "serial"]


def _with(**kw) -> list[str]:
    """BASE with options replaced (None drops one); underscores in names become dashes."""
    opts = dict(zip(BASE[::2], BASE[1::2]))
    for k, v in kw.items():
        key = "--" + k.replace("_", "-")
        if v is None:
            opts.pop(key, None)
        else:
            opts[key] = v
    return [x for kv in opts.items() for x in kv]


CATALOG = {
    "unknown-suite": (_with(suite="toyy"), ["unknown suite 'toyy'", "Did you mean 'toy'?"]),
    "unknown-task": (_with(tasks="bandit,reachh"), ["unknown task 'reachh'", "Did you mean 'reach'?"]),
    "unknown-method": (_with(methods="gaussian_pp"), ["unknown method 'gaussian_pp'", "Did you mean 'gaussian_ppo'?"]),
    "bad-budget": (_with(budget="smok"), ["unknown budget 'smok'", "smoke, quick, standard, paper"]),
    "malformed-set": (_with() + ["--set", "actor_lr"], ["malformed --set 'actor_lr'", "KEY=VALUE"]),
    "malformed-set-empty-value": (_with() + ["--set", "actor_lr="], ["malformed --set"]),
    "mistyped-set-key": (_with() + ["--set", "actor_lrr=1"], ["actor_lrr", "did you mean 'actor_lr'?"]),
    "mistyped-prefixed-set-key": (_with() + ["--set", "gaussian_ppo.actor_lrr=1"],
                                  ["actor_lrr", "did you mean 'gaussian_ppo.actor_lr'?"]),
    "unselected-method-prefix": (_with() + ["--set", "nosuch.clip=1"], ["'nosuch' is not a selected method"]),
    "bad-set-value": (_with() + ["--set", "actor_lr=fast"], ["actor_lr=fast", "float"]),
    "bad-set-literal": (_with() + ["--set", "init=warm"], ["init=warm", "pretrained, scratch"]),
    "unknown-policy-setting": (_with() + ["--set", "policy.lrr=1"], ["unknown policy setting 'lrr'"]),
    "negative-seeds": (_with(seeds="-1"), ["--seeds must be a positive integer", "'-1'"]),
    "zero-seeds": (_with(seeds="0"), ["--seeds must be a positive integer"]),
    "non-integer-seeds": (_with(seeds="1.5"), ["--seeds must be a positive integer", "'1.5'"]),
    "text-seeds": (_with(seeds="two"), ["--seeds must be a positive integer"]),
    "empty-method-list": (_with(methods=","), ["empty method list"]),
    "blank-method-list": (_with(methods=" "), ["empty method list"]),
    "empty-task-list": (_with(tasks=","), ["empty task list"]),
    "zero-workers": (_with(workers="0"), ["--workers must be a positive integer"]),
    "zero-threads": (_with(threads="0"), ["--threads must be a positive integer"]),
    "negative-gpus": (_with(gpus_per_trial="-1"), ["--gpus-per-trial must be >= 0"]),
    "unknown-device": (_with(device="tpu"), ["unknown device 'tpu'", "auto, cpu, cuda, cuda:N"]),
    "unsupported-device": (_with(device="mps"), ["unsupported device 'mps'", "auto, cpu, cuda, cuda:N"]),
    "unknown-scheduler": (_with(scheduler="slurm"), ["invalid choice", "'slurm'"]),
    "missing-suite": (_with(suite=None), ["--suite"]),
    "unknown-flag": (_with() + ["--bogus"], ["unrecognized arguments: --bogus"]),
}


@pytest.mark.parametrize("case", CATALOG)
def test_run_bad_input(case, capfd, tmp_path):
    argv, needles = CATALOG[case]
    res = tmp_path / "res"
    rc, _, err = cli(capfd, "run", *argv, "--results", res)
    assert_user_error(rc, err, *needles)
    assert not (res / RESULTS_FILE).exists() and not list(tmp_path.rglob("*.parquet"))


def test_unknown_command(capfd):
    rc, _, err = cli(capfd, "frobnicate")
    assert_user_error(rc, err, "invalid choice")


def test_unwritable_results_dir(capfd, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    rc, _, err = cli(capfd, "run", *BASE, "--results", blocker / "res")
    assert_user_error(rc, err, "not writable", str(blocker / "res"))
    assert blocker.read_text() == "not a directory" and not list(tmp_path.rglob("*.parquet"))


def test_corrupt_results_left_untouched(capfd, tmp_path):
    res = tmp_path / "res"
    res.mkdir()
    junk = b"PAR1 this is not a parquet file \x00\x01\x02"
    (res / RESULTS_FILE).write_bytes(junk)
    rc, _, err = cli(capfd, "run", *BASE, "--results", res)
    assert_user_error(rc, err, "corrupt", RESULTS_FILE)
    assert (res / RESULTS_FILE).read_bytes() == junk
    assert sorted(p.name for p in res.iterdir() if p.name != ".lock") == [RESULTS_FILE]


def test_incompatible_schema_version(capfd, tmp_path):
    res = tmp_path / "res"
    res.mkdir()
    row = {c: None for c in COLUMNS} | {"trial_id": "x", "status": "ok", "schema_version": RESULTS_SCHEMA_VERSION + 1}
    pd.DataFrame([row]).to_parquet(res / RESULTS_FILE, index=False)
    before = (res / RESULTS_FILE).read_bytes()
    rc, _, err = cli(capfd, "run", *BASE, "--results", res)
    assert_user_error(rc, err, "schema version", str(RESULTS_SCHEMA_VERSION + 1), "new --results directory")
    assert (res / RESULTS_FILE).read_bytes() == before


@NO_CUDA
@pytest.mark.parametrize("scheduler", ["serial", "ray"])
def test_gpu_requested_without_cuda(scheduler, capfd, tmp_path):
    res = tmp_path / "res"
    t0 = time.monotonic()
    rc, _, err = cli(capfd, "run", *_with(scheduler=scheduler), "--gpus-per-trial", "1", "--results", res)
    assert_user_error(rc, err, "--gpus-per-trial", "CUDA")
    assert time.monotonic() - t0 < 30
    assert not list(tmp_path.rglob("*.parquet"))


@NO_CUDA
def test_cuda_device_without_cuda(capfd, tmp_path):
    rc, _, err = cli(capfd, "run", *_with(device="cuda"), "--results", tmp_path / "res")
    assert_user_error(rc, err, "device 'cuda'", "no CUDA GPU", "--device cpu")
    assert not list(tmp_path.rglob("*.parquet"))


@pytest.mark.parametrize("address, needle", [("127.0.0.1:1", "cannot reach Ray cluster"),
                                             ("ray://127.0.0.1:1", "cannot reach Ray cluster"),
                                             ("no-port-here", "not HOST:PORT")])
def test_unreachable_ray_address(address, needle, capfd, tmp_path):
    import ray

    res = tmp_path / "res"
    t0 = time.monotonic()
    rc, _, err = cli(capfd, "run", *_with(scheduler="ray"), "--ray-address", address, "--results", res)
    assert_user_error(rc, err, needle, address)
    assert time.monotonic() - t0 < 30, "an unreachable cluster must fail fast"
    assert not ray.is_initialized()
    assert not list(tmp_path.rglob("*.parquet"))


# ---------------------------------------------------------------------------------------------
# bench report / demos


def test_report_without_results(capfd, tmp_path):
    rc, _, err = cli(capfd, "report", "--results", tmp_path / "missing", "--out", tmp_path / "out")
    assert_user_error(rc, err, "does not exist")
    (tmp_path / "empty").mkdir()
    rc, _, err = cli(capfd, "report", "--results", tmp_path / "empty", "--out", tmp_path / "out")
    assert_user_error(rc, err, "no results")
    assert not (tmp_path / "out" / "leaderboard.md").exists()


def test_demos(capfd):
    rc, out, err = cli(capfd, "demos", "--suite", "toy", "--tasks", "bandit", "--budget", "smoke")
    assert rc == 0, err
    assert out.startswith("toy/bandit: ") and f"{BUDGETS['smoke'].demo_episodes} episodes" in out
    rc, _, err = cli(capfd, "demos", "--suite", "toy", "--tasks", "bandot")
    assert_user_error(rc, err, "Did you mean 'bandit'?")


def test_perf_command_writes_its_table(capfd, tmp_path):
    """`bench perf` (a benchmark, so no speed is asserted): the ceiling, each method's throughput as a
    fraction of it, the phase split and NFE are printed and written to JSON."""
    out = tmp_path / "perf.json"
    rc, stdout, err = cli(capfd, "perf", "--suite", "toy", "--tasks", "bandit", "--methods", "gaussian_ppo,dppo",
                          "--budget", "smoke", "--iterations", "1", "--report-trials", "0", "--json", out)
    assert rc == 0, err
    data = json.loads(out.read_text())
    assert [c["method"] for c in data["ceilings"]["bandit"]] == ["gaussian_ppo", "dppo"]
    assert all(c["env_steps_per_s"] > 0 for c in data["ceilings"]["bandit"])
    rows = {r["method"]: r for r in data["methods"]}
    assert set(rows) == {"gaussian_ppo", "dppo"} and all("error" not in r for r in rows.values())
    for r in rows.values():
        assert 0 < r["fraction_of_ceiling"] and r["env_steps"] > 0 and r["peak_rss_mb"] > 0
        assert set(r["split_s"]) == {"env", "sample", "value", "update"}
    assert rows["dppo"]["nfe_per_env_step"] > rows["gaussian_ppo"]["nfe_per_env_step"] > 0
    assert "raw env ceiling" in stdout and "of ceiling" in stdout
    assert stdout.splitlines()[0] == data["machine"] and data["machine"].startswith("machine: ")


def test_perf_trial_mode_times_one_whole_trial_and_splits_it(capfd, tmp_path):
    """`bench perf --trial`: one whole trial, evaluations included, its time split into the build,
    training's phases and evaluation (whose env stepping and sampling are kept out of training's); with
    --threads, the trial's process runs that many torch threads and the machine line says so."""
    out = tmp_path / "perf.json"
    rc, stdout, err = cli(capfd, "perf", "--trial", "--suite", "toy", "--tasks", "bandit", "--methods", "dppo",
                          "--budget", "smoke", "--threads", "2", "--json", out)
    assert rc == 0, err
    data = json.loads(out.read_text())
    (row,) = data["trials"]
    assert data["threads"] == row["threads"] == 2 and "2 torch thread(s) per job" in data["machine"]
    budget = BUDGETS["smoke"]
    assert "error" not in row and row["env_steps"] >= budget.env_steps
    assert row["eval_points"] == budget.env_steps // budget.eval_every + 1
    assert row["eval_episodes"] == row["eval_points"] * budget.eval_episodes
    train, ev = row["train_s"], row["eval_split_s"]
    assert all(v >= 0 for v in train.values()) and train["env"] > 0 and train["sample"] > 0
    assert 0 < ev["env"] + ev["sample"] <= row["eval_s"] < row["wall_s"]
    assert abs(row["build_s"] + sum(train.values()) + row["eval_s"] - row["wall_s"]) < 1e-6
    assert stdout.splitlines()[0] == data["machine"] and "toy/bandit/dppo/seed0 (smoke)" in stdout
    bad = tmp_path / "bad.json"
    rc, _, err = cli(capfd, "perf", "--trial", "--suite", "toy", "--methods", "dppo", "--threads", "0", "--json", bad)
    assert_user_error(rc, err, "--threads must be a positive integer")
    assert not bad.exists()


# ---------------------------------------------------------------------------------------------
# budgets and the dry-run plan


@pytest.mark.parametrize("suite_name", SUITES.names())
def test_dry_run_plans_enough_iterations_on_every_suite(suite_name, capfd, tmp_path):
    """Every registered method runs >= 10 iterations at quick and >= 50 at standard on every task of
    every suite; the plan runs and writes nothing."""
    for budget, least in (("quick", 10), ("standard", 50)):
        rc, out, err = cli(capfd, "run", "--suite", suite_name, "--tasks", "all", "--methods", "all", "--seeds", "1",
                           "--budget", budget, "--results", tmp_path / "r", "--dry-run", "--json")
        assert rc == 0, err
        trials = json.loads(out)["trials"]
        assert {t["method"] for t in trials} == set(METHODS.names())
        for t in trials:
            assert {"suite", "task", "method", "seed", "iterations", "env_steps", "eval_points"} <= set(t)
            assert t["iterations"] >= least, (budget, t)
            assert t["env_steps_per_iteration"] * (t["iterations"] - 1) < t["env_steps"]
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("suite_name", ["metaworld", "robosuite"])
def test_manipulation_trains_on_at_least_100_demonstrations_from_quick_up(suite_name, capfd, tmp_path):
    """The plan states each trial's demonstrations: >= 100 per task at quick and above (10 at smoke)."""
    for budget, least in (("smoke", 10), ("quick", 100), ("standard", 100), ("paper", 100)):
        rc, out, err = cli(capfd, "run", "--suite", suite_name, "--methods", "grpo,gaussian_ppo", "--seeds", "1",
                           "--budget", budget, "--results", tmp_path / "r", "--dry-run", "--json")
        assert rc == 0, err
        plan = json.loads(out)
        for t in plan["trials"]:
            assert t["demo_episodes"] >= least and t["bc_steps"] > 0, (budget, t)
            assert (t["demo_episodes"] == 10) == (budget == "smoke")
        assert all(p["demo_episodes"] >= least for p in plan["pretraining"])


def test_the_plan_states_each_familys_recipe_and_one_build_per_shared_start(capfd, tmp_path):
    rc, out, err = cli(capfd, "run", "--suite", "toy", "--tasks", "reach", "--methods", "grpo,gaussian_ppo",
                       "--seeds", "3", "--budget", "smoke", "--results", tmp_path / "r", "--dry-run", "--json",
                       "--set", "policy.diffusion_bc_steps=900", "--set", "policy.shared_start=true")
    assert rc == 0, err
    plan = json.loads(out)
    steps = {(t["method"], t["seed"]): t["bc_steps"] for t in plan["trials"]}
    assert {s for (m, _), s in steps.items() if m == "grpo"} == {900}
    assert {s for (m, _), s in steps.items() if m == "gaussian_ppo"} == {300}  # smoke's own
    assert all(t["shared_start"] for t in plan["trials"])
    assert sorted((p["family"], p["seed"], p["bc_steps"]) for p in plan["pretraining"]) == [
        ("diffusion", 0, 900), ("gaussian", 0, 300)]  # one start per family for the three seeds
    assert not (tmp_path / "r").exists()


def test_custom_budget_is_typed_validated_recorded_and_hashed(capfd, tmp_path):
    base = ["run", "--suite", "toy", "--tasks", "bandit", "--methods", "dppo", "--seeds", "1", "--budget", "smoke",
            "--results", tmp_path / "r"]
    for bad, needle in (("budget.env_stepz=5", "budget.env_stepz"), ("budget.env_steps=lots", "type int"),
                        ("budget.eval_every=0", "positive"), ("budget.name=x", "--budget")):
        assert_user_error(*cli(capfd, *base, "--set", bad)[::2], needle)
    assert not (tmp_path / "r").exists()
    rc, out, err = cli(capfd, *base, "--set", "budget.env_steps=500", "--set", "budget.eval_every=250",
                       "--dry-run", "--json")
    plan = json.loads(out)["trials"][0]
    assert rc == 0 and plan["env_steps"] == 500 and plan["eval_points"] == 3
    spec = TrialSpec("toy", "bandit", "dppo", 0, "smoke", (("budget.env_steps", "500"),))
    assert config_hash(spec) != config_hash(TrialSpec("toy", "bandit", "dppo", 0, "smoke"))
    result = run_trial(spec)
    assert result.ok, result.error
    assert result.meta["budget_spec"]["env_steps"] == 500
    assert 500 <= result.records[-1]["env_steps"] <= 500 + 8 * 1


def test_build_progress_is_printed_and_the_plan_counts_pretraining_to_build(capfd, tmp_path, monkeypatch):
    """A sweep names each cache entry it builds (demos, pretraining); the plan lists the pretrained
    policies not yet cached, with the build seconds measured by earlier trials, in its wall time."""
    monkeypatch.setenv("DIFFRL_BENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr("bench.plan.REPO", tmp_path)  # no committed reference sweeps: nothing measured yet
    base = ["run", "--suite", "toy", "--tasks", "bandit", "--methods", "dppo", "--budget", "smoke",
            "--results", tmp_path / "r", "--scheduler", "serial"]
    rc, out, _ = cli(capfd, *base, "--seeds", "1", "--dry-run", "--json")
    builds = json.loads(out)["pretraining"]
    assert rc == 0 and [(b["task"], b["family"], b["seed"]) for b in builds] == [("bandit", "diffusion", 0)]
    assert builds[0]["estimated_s"] is None and not Path(builds[0]["path"]).exists()
    rc, _, err = cli(capfd, *base, "--seeds", "1")
    assert rc == 0, err
    for needle in ("building toy/bandit demonstrations", "built toy/bandit demonstrations in",
                   "pretraining toy/bandit diffusion policy (seed", "BC steps", "built toy/bandit pretrained"):
        assert needle in err, needle
    assert Path(builds[0]["path"]).exists()
    rc, out, _ = cli(capfd, *base, "--seeds", "2", "--dry-run", "--json")
    plan = json.loads(out)
    assert [b["seed"] for b in plan["pretraining"]] == [1]
    build_s = plan["pretraining"][0]["estimated_s"]
    assert build_s > 0 and plan["pretraining_without_estimate"] == 0
    trials_s = sum(t["estimated_s"] for t in plan["trials"])
    assert plan["estimated_wall_s"] == pytest.approx((trials_s + build_s) / plan["workers"], abs=0.1)
    rc, out, _ = cli(capfd, *base, "--seeds", "2", "--dry-run", "--json", "--set", "policy.diffusion_bc_steps=600")
    longer = json.loads(out)["pretraining"]  # twice smoke's 300 steps: twice the build
    assert [b["bc_steps"] for b in longer] == [600, 600]
    assert longer[1]["estimated_s"] == pytest.approx(2 * build_s, abs=0.2)


def test_eta_counts_pretraining_still_to_build_and_learns_from_finished_work(tmp_path):
    from bench.scheduler import Progress

    entry = tmp_path / "policy.pt"
    prog = Progress(2, t0=time.time(), workers=2, estimates={"a": 100.0, "b": 60.0}, builds=[(entry, 40.0)])
    assert prog.eta() == pytest.approx((100 + 60 + 40) / 2)
    entry.touch()  # built, and trial a finished, in 280 s on 2 workers: twice the estimate
    prog.t0, prog.finished = time.time() - 140.0, ["a"]
    assert prog.eta() == pytest.approx(60 * 2 / 2, rel=0.01)
    assert Progress(2, t0=time.time() - 10.0, finished=["a"]).eta() == pytest.approx(10.0, rel=0.05)


@pytest.mark.parametrize("suite_name", [n for n in SUITES.names() if SUITES.get(n).requires])
def test_a_missing_simulator_names_its_extra_and_every_extra_exists(suite_name, capfd, tmp_path, monkeypatch):
    import tomllib

    extras = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    suite = SUITES.get(suite_name)
    for _, requirement in suite.requires:
        extra = requirement.partition("[")[2].rstrip("]")
        assert requirement.startswith("diffrl-bench[") and extra in extras, requirement
        assert extra in extras["all"][0].partition("[")[2].rstrip("]").split(",")
    module = suite.requires[0][0]
    monkeypatch.setitem(sys.modules, module, None)  # import of it raises ImportError, as when not installed
    rc, _, err = cli(capfd, "run", "--suite", suite_name, "--methods", "grpo", "--budget", "smoke",
                     "--results", tmp_path / "r")
    assert_user_error(rc, err, module, f"diffrl-bench[{suite.requires[0][1].partition('[')[2]}")
    assert not (tmp_path / "r" / RESULTS_FILE).exists()


def test_merge_adds_other_directories_trials_and_refuses_conflicting_rows(capfd, tmp_path):
    a, b, into = tmp_path / "a", tmp_path / "b", tmp_path / "into"
    for d, m in ((a, "gaussian_ppo"), (b, "dppo")):
        rc, _, err = cli(capfd, "run", "--suite", "toy", "--tasks", "bandit", "--methods", m, "--budget", "smoke",
                         "--seeds", "1", "--scheduler", "serial", "--results", d)
        assert rc == 0, err
    rc, out, err = cli(capfd, "merge", "--results", a, b, "--into", into)
    assert rc == 0 and "merged 2 new trial(s)" in out, err
    merged = pd.read_parquet(into / RESULTS_FILE)
    parts = pd.concat([pd.read_parquet(d / RESULTS_FILE) for d in (a, b)]).sort_values(["trial_id", "eval_index"])
    pd.testing.assert_frame_equal(merged.reset_index(drop=True), parts.reset_index(drop=True))
    curves = pd.read_parquet(into / "curves.parquet")
    assert set(curves.trial_id) == set(merged.trial_id) and len(curves) == sum(
        len(pd.read_parquet(d / "curves.parquet")) for d in (a, b))
    # the merged directory resumes like one sweep: nothing left to run
    rc, out, _ = cli(capfd, "run", "--suite", "toy", "--tasks", "bandit", "--methods", "gaussian_ppo,dppo",
                     "--budget", "smoke", "--seeds", "1", "--scheduler", "serial", "--results", into)
    assert rc == 0 and "2 already done, 0 to run" in out
    rc, out, _ = cli(capfd, "merge", "--results", a, "--into", into)  # identical copies: kept once
    assert rc == 0 and "merged 0 new" in out
    bad = pd.read_parquet(a / RESULTS_FILE)
    bad.loc[bad.index[-1], "normalized_score"] += 1.0
    bad.attrs = {}  # as another tool writes it, without a checksum (a stale one reads as corrupt)
    bad.to_parquet(a / RESULTS_FILE, index=False)
    before = (into / RESULTS_FILE).read_bytes()
    rc, _, err = cli(capfd, "merge", "--results", a, "--into", into)
    assert_user_error(rc, err, "different rows")
    assert (into / RESULTS_FILE).read_bytes() == before


def test_unusable_cache_ray_address_and_memory_are_refused_before_anything_is_created(capfd, tmp_path, monkeypatch):
    """Each one line, exit 2, with no results directory created."""
    blocker = tmp_path / "cache-file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("DIFFRL_BENCH_CACHE", str(blocker / "sub"))
    rc, _, err = cli(capfd, "run", *BASE, "--results", tmp_path / "r1")
    assert_user_error(rc, err, "cache directory", "is a file, not a directory", "DIFFRL_BENCH_CACHE")
    monkeypatch.setenv("DIFFRL_BENCH_CACHE", str(tmp_path / "cache"))
    rc, _, err = cli(capfd, "run", *_with(scheduler="ray"), "--ray-address", "127.0.0.1:1", "--results",
                     tmp_path / "r2")
    assert_user_error(rc, err, "cannot reach Ray cluster")
    rc, _, err = cli(capfd, "run", *BASE, "--memory-per-trial", "50", "--results", tmp_path / "r3")
    assert_user_error(rc, err, "at least 512 MB", "imports")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith("r")] and not (tmp_path / "cache").exists()


def test_report_and_merge_onto_a_file_are_one_line(capfd, tmp_path):
    src = Path(__file__).parents[1] / "results/reference-fpo-quick"
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc, _, err = cli(capfd, "report", "--results", src, "--out", blocker)
    assert_user_error(rc, err, "--out", "is a file")
    rc, _, err = cli(capfd, "merge", "--results", src, "--into", blocker / "sub")
    assert_user_error(rc, err, "--into", "is a file")
    assert blocker.read_text() == "x"


def test_a_full_disk_under_the_report_is_one_line(capfd, tmp_path, monkeypatch):
    import errno

    from bench import report

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "out" / "aggregates.csv"))

    monkeypatch.setattr(report, "write_numbers", full)
    rc, _, err = cli(capfd, "report", "--results", Path(__file__).parents[1] / "results/reference-fpo-quick",
                     "--out", tmp_path / "out", "--reps", "20")
    assert_user_error(rc, err, "cannot write the report", "No space left on device", "aggregates.csv")
