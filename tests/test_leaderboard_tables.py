"""scripts/leaderboard_tables.py: the per-task tables of docs/results/leaderboard.md from results rows."""

import importlib.util
from pathlib import Path

import pandas as pd

_spec = importlib.util.spec_from_file_location("leaderboard_tables",
                                               Path(__file__).parents[1] / "scripts/leaderboard_tables.py")
leaderboard_tables = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(leaderboard_tables)


def _trial(suite, task, method, seed, start, final, finished, chash="h1", nfe=800.0, steps=100.0):
    tid = f"{suite}-{task}-{method}-{seed}-{chash}"
    return [{"suite": suite, "budget": "quick", "task": task, "method": method, "seed": seed, "config_hash": chash,
             "trial_id": tid, "status": "ok", "eval_index": i, "env_steps": 100.0 * i, "nfe": nfe * i,
             "grad_steps": steps * i, "normalized_score": score, "eval_sampler": "ddpm", "finished_at": finished}
            for i, score in enumerate([start, (start + final) / 2, final])]


def test_cells_average_finished_seeds_and_count_only_each_seeds_latest_trial():
    rows = (_trial("metaworld", "push-v3", "grpo", 0, 10, 30, "2026-01-01")
            + _trial("metaworld", "push-v3", "grpo", 1, 20, 50, "2026-01-02")
            + _trial("metaworld", "push-v3", "grpo", 1, 0, 0, "2026-01-01", chash="old")  # superseded
            + _trial("metaworld", "reach-v3", "grpo", 0, 40, 20, "2026-01-01", nfe=400.0, steps=50.0)
            + _trial("gym", "hopper", "dppo", 0, 5, 9, "2026-01-01"))
    c = leaderboard_tables.cells(pd.DataFrame(rows)).set_index(["suite", "task", "method"])
    push = c.loc[("metaworld", "push-v3", "grpo")]
    assert (push["start"], push["final"], push["seeds"]) == (15, 40, 2)
    assert push["grad_steps"] == 200 and push["nfe_per_step"] == 8.0

    md = leaderboard_tables.table(c.reset_index(), ["metaworld", "gym"])
    lines = md.splitlines()
    assert lines[0] == "Seeds per cell: 1, or as bracketed."
    assert lines[2].split(" | ")[2:5] == ["push-v3", "reach-v3", "hopper"]
    dppo, grpo = lines[4], lines[5]
    assert grpo == "| grpo | ddpm | 15 -> 40 (2) | 40 -> 20 | not yet | 150 | 6.0 | - | - |"
    assert dppo == "| dppo | ddpm | not yet | not yet | 5 -> 9 | - | - | 200 | 8.0 |"


def test_runs_view_counts_changes_and_head_to_head_with_a_level_band():
    rows = (_trial("gym", "hopper", "grpo", 0, 10, 30, "2026-01-01")
            + _trial("gym", "hopper", "grpo", 1, 20, 20.4, "2026-01-01")  # within LEVEL: held
            + _trial("gym", "hopper", "mix_grpo", 0, 10, 40, "2026-01-01")
            + _trial("gym", "hopper", "mix_grpo", 1, 25, 10, "2026-01-01")
            + _trial("gym", "hopper", "mix_grpo", 2, 5, 6, "2026-01-01"))  # no grpo seed 2: unpaired
    r = leaderboard_tables.runs(pd.DataFrame(rows))
    assert leaderboard_tables.changes(r).splitlines()[2:] == ["| grpo | 1 / 1 / 0 |", "| mix_grpo | 2 / 0 / 1 |"]
    vs = leaderboard_tables.versus(r, [("mix_grpo", "grpo")]).splitlines()[2:]
    # seed 0: 40 vs 30 final, +30 vs +20 change; seed 1: 10 vs 20.4, -15 vs +0.4
    assert vs == ["| mix_grpo vs grpo | gym | 2 | 1 / 0 / 1 | 1 / 0 / 1 |"]
    tables = leaderboard_tables.run_tables(r, "gym").splitlines()
    assert tables[0] == "### gym / hopper" and tables[2] == "| method | seed 0 | seed 1 | seed 2 |"
    assert tables[4:] == ["| grpo | 10.0 -> 30.0 | 20.0 -> 20.4 | - |",
                          "| mix_grpo | 10.0 -> 40.0 | 25.0 -> 10.0 | 5.0 -> 6.0 |"]


def test_committed_runs_doc_matches_the_committed_leaderboard():
    root = Path(__file__).parents[1]
    doc = leaderboard_tables.runs_doc(leaderboard_tables.load(root / "results/leaderboard"), "results/leaderboard")
    assert (root / "docs/results/leaderboard-runs.md").read_text() == doc


def test_counts_take_only_seeds_finished_on_every_task_of_the_suite():
    rows = (_trial("metaworld", "push-v3", "grpo", 0, 10, 30, "2026-01-01")
            + _trial("metaworld", "reach-v3", "grpo", 0, 10, 30, "2026-01-01")
            + _trial("metaworld", "push-v3", "grpo", 1, 10, 30, "2026-01-01")  # reach-v3 seed 1 not yet
            + _trial("gym", "hopper", "grpo", 1, 10, 30, "2026-01-01"))  # gym has one task: complete
    r = leaderboard_tables.complete(leaderboard_tables.runs(pd.DataFrame(rows)))
    assert sorted(zip(r["suite"], r["task"], r["seed"])) == [
        ("gym", "hopper", 1), ("metaworld", "push-v3", 0), ("metaworld", "reach-v3", 0)]


def test_compare_results_tells_equal_tables_from_a_changed_score(tmp_path):
    import shutil
    import subprocess
    import sys

    root = Path(__file__).parents[1]
    src = root / "results/reference-toy-quick"
    copy = tmp_path / "copy"
    shutil.copytree(src, copy)
    script = [sys.executable, str(root / "scripts/compare_results.py"), str(src), str(copy)]
    same = subprocess.run(script, capture_output=True, text=True, cwd=root)
    assert same.returncode == 0 and same.stdout.startswith("equal:")
    df = pd.read_parquet(copy / "results.parquet")
    df.loc[df.index[-1], "normalized_score"] += 1e-9
    df.attrs = {}  # written as another tool would, without a checksum (a stale one would read as corrupt)
    df.to_parquet(copy / "results.parquet")
    diff = subprocess.run(script, capture_output=True, text=True, cwd=root)
    assert diff.returncode == 1 and diff.stdout.startswith("different:")
