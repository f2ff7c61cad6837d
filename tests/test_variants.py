"""Variants side by side: a trial given other settings is its own row in the report (`dppo[actor_lr=3e-5]`),
never a superseded rerun; `--sweep KEY=a,b` expands variants as a trial dimension, in --dry-run too."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from bench.cli import main

SMOKE = ["--suite", "toy", "--tasks", "bandit", "--seeds", "1", "--budget", "smoke", "--scheduler", "serial"]


def test_a_sweep_expands_variants_and_leaves_other_methods_alone(tmp_path, capfd):
    rc = main(["run", *SMOKE, "--methods", "dppo,grpo", "--sweep", "dppo.actor_lr=1e-4,3e-5", "--sweep",
               "policy.denoising_steps=4,8", "--results", str(tmp_path / "r"), "--dry-run", "--json"])
    out, err = capfd.readouterr()
    assert rc == 0, err
    got = sorted((t["method"], t["variant"]) for t in json.loads(out)["trials"])
    assert got == sorted([("dppo", f"actor_lr={lr}, policy.denoising_steps={k}") for lr in ("0.0001", "3e-05")
                          for k in (4, 8)] + [("grpo", f"policy.denoising_steps={k}") for k in (4, 8)])
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("item, needle", [("dppo.actor_lr", "write KEY=a,b,c"), ("dppo.actor_lr=", "write KEY=a,b,c"),
                                          ("dppo.actor_lr=0,x", "actor_lr")])
def test_a_bad_sweep_is_one_line_and_exit_2(item, needle, tmp_path, capfd):
    rc = main(["run", *SMOKE, "--methods", "dppo", "--sweep", item, "--results", str(tmp_path / "r")])
    err = capfd.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "r").exists()


def test_a_rerun_with_other_settings_is_a_variant_beside_the_first(tmp_path, capfd):
    results, out = tmp_path / "r", tmp_path / "rep"
    assert main(["run", *SMOKE, "--methods", "dppo", "--results", str(results)]) == 0
    assert main(["run", *SMOKE, "--methods", "dppo", "--set", "dppo.actor_lr=3e-5", "--results", str(results)]) == 0
    lines = capfd.readouterr().out
    assert "toy/bandit/dppo[actor_lr=3e-05]/seed0 ok" in lines
    assert main(["run", *SMOKE, "--methods", "dppo", "--set", "dppo.actor_lr=3e-5", "--results", str(results)]) == 0
    assert "0 to run" in capfd.readouterr().out  # an identical config still resumes, nothing reruns
    assert main(["report", "--results", str(results), "--out", str(out), "--reps", "50"]) == 0
    agg = pd.read_csv(out / "aggregates.csv")
    assert {"dppo", "dppo[actor_lr=3e-05]"} <= set(agg["method"])
    assert "superseded" not in (out / "leaderboard.md").read_text().lower()
