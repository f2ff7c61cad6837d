"""An outside package with an entry point, as docs/guide/plugins.md walks it: built and installed into a temp
dir (never into this environment), its method run through Ray on toy and shown by `bench report`."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).parents[1]
BENCH = Path(sys.executable).with_name("bench")


@pytest.mark.slow
def test_outside_package_with_an_entry_point_runs_through_ray_and_the_report(tmp_path):
    src = tmp_path / "src"
    shutil.copytree(ROOT / "docs" / "example-plugin", src)
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--target", str(site), str(src)], check=True, capture_output=True, text=True)
    assert list(site.glob("diffrl_bench_vpg-*.dist-info/entry_points.txt"))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]),
           "RAY_AUTH_MODE": "disabled"}
    listed = subprocess.run([str(BENCH), "list"], env=env, capture_output=True, text=True, check=True).stdout
    assert "vpg" in listed and "gaussian" in listed.split("vpg", 1)[1].splitlines()[0]

    results, report = tmp_path / "results", tmp_path / "report"
    run = subprocess.run([str(BENCH), "run", "--suite", "toy", "--tasks", "bandit", "--methods", "vpg,gaussian_ppo",
                          "--budget", "smoke", "--seeds", "2", "--scheduler", "ray", "--workers", "2",
                          "--results", str(results)], env=env, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    rows = pd.read_parquet(results / "results.parquet")
    vpg = rows[rows.method == "vpg"]
    assert set(vpg.status) == {"ok"} and sorted(vpg.seed.unique()) == [0, 1]
    assert (vpg.groupby("trial_id").env_steps.max() >= 1536).all()  # the whole smoke budget, seeded rows
    assert vpg.grad_steps.max() > 0

    rep = subprocess.run([str(BENCH), "report", "--results", str(results), "--out", str(report)], env=env,
                         capture_output=True, text=True, timeout=600)
    assert rep.returncode == 0, rep.stderr[-3000:]
    text = (report / "leaderboard.md").read_text()
    assert "vpg" in text and "gaussian_ppo" in text
    # without the package on the path the method is unknown again: nothing was installed here
    gone = subprocess.run([str(BENCH), "list"], capture_output=True, text=True, check=True).stdout
    assert "vpg" not in gone


@pytest.mark.slow
def test_outside_suite_with_an_entry_point_passes_its_checks_and_runs_through_ray_and_the_report(tmp_path):
    """docs/example-suite-plugin/ (a MuJoCo point mass), installed into a temp dir: `bench check --suite`
    passes, a diffusion and a Gaussian method run on it through Ray, and `bench report` ranks them."""
    src, site = tmp_path / "src", tmp_path / "site"
    shutil.copytree(ROOT / "docs" / "example-suite-plugin", src)
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--target", str(site), str(src)], check=True, capture_output=True, text=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]),
           "RAY_AUTH_MODE": "disabled", "DIFFRL_BENCH_CACHE": str(tmp_path / "cache")}
    check = subprocess.run([str(BENCH), "check", "--suite", "pointmass"], env=env, capture_output=True, text=True,
                           timeout=600)
    assert check.returncode == 0 and "3 of 3 checks passed" in check.stdout, check.stdout + check.stderr[-2000:]

    results, report = tmp_path / "results", tmp_path / "report"
    run = subprocess.run([str(BENCH), "run", "--suite", "pointmass", "--methods", "dppo,gaussian_ppo", "--budget",
                          "smoke", "--seeds", "1", "--scheduler", "ray", "--workers", "2", "--results", str(results)],
                         env=env, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    rows = pd.read_parquet(results / "results.parquet")
    assert set(rows.status) == {"ok"} and set(rows.method) == {"dppo", "gaussian_ppo"}
    assert (rows.groupby("trial_id").env_steps.max() >= 1536).all() and bool(rows.resume_exact.all())
    rep = subprocess.run([str(BENCH), "report", "--results", str(results), "--out", str(report)], env=env,
                         capture_output=True, text=True, timeout=600)
    assert rep.returncode == 0, rep.stderr[-3000:]
    assert "pointmass" in (report / "leaderboard.md").read_text()
