"""The last evaluation, the one results are ranked on, runs more episodes than the others (200 from `quick`
up); its first episodes are an ordinary evaluation's (the same states and noise), and `bench eval` on the
export reproduces it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench import results as res
from bench.cli import main
from bench.config import BUDGETS
from bench.evaluation import Evaluator
from bench.overrides import resolve_budget
from bench.registry import SUITES


def test_every_budget_from_quick_up_ends_with_200_episodes_and_at_least_50_before():
    for suite_name in ("toy", "metaworld", "robosuite", "gym"):
        suite = SUITES.get(suite_name)()
        for name in ("quick", "standard", "paper"):
            b = suite.budget(BUDGETS[name])
            assert b.last_eval_episodes >= 200, (suite_name, name)
            assert b.eval_episodes >= 50, (suite_name, name)
            if name == "standard":
                assert b.env_steps // b.eval_every + 1 >= 10, (suite_name, "evaluation points")
        assert suite.budget(BUDGETS["smoke"]).final_eval_episodes == 0  # smoke stays small
    mw = SUITES.get("metaworld")().budget(BUDGETS["quick"])
    assert mw.last_eval_episodes % 50 == 0  # every held-out goal equally often


def test_the_last_evaluation_extends_an_ordinary_one():
    suite = SUITES.get("toy")()
    spec = suite.spec("bandit")  # a continuous return per episode
    ev = Evaluator(suite, "bandit", spec, 16, 3, last_episodes=40)
    rng = np.random.default_rng(0)
    w = rng.normal(size=(spec.obs_dim, spec.act_dim))

    def act(obs):
        import torch

        noise = torch.randn((obs.shape[0], spec.horizon_steps, spec.act_dim), generator=ev.generator)
        return torch.tanh(obs.double() @ torch.as_tensor(w))[:, None].float() + 0.3 * noise

    from bench.data import Normalizer

    norm = Normalizer.from_bounds(spec.obs_low, spec.obs_high, spec.act_dim)
    short, last = ev.run(norm, act), ev.run(norm, act, last=True)
    assert len(short[0]) == 16 and len(last[0]) == 40
    np.testing.assert_array_equal(last[0][:16], short[0])  # the same states and noise first
    np.testing.assert_array_equal(last[1][:16], short[1])
    assert not np.array_equal(last[0][16:32], short[0])  # then further states
    ev.close()


@pytest.fixture(scope="module")
def trial(tmp_path_factory):
    results = tmp_path_factory.mktemp("final") / "r"
    argv = ["run", "--suite", "toy", "--tasks", "reach", "--methods", "gaussian_ppo", "--seeds", "1", "--budget",
            "smoke", "--scheduler", "serial", "--set", "budget.final_eval_episodes=40", "--results", str(results)]
    assert main(argv) == 0
    return results, res.load(results).sort_values("eval_index")


def test_a_trials_rows_carry_each_evaluations_episodes(trial):
    _, rows = trial
    smoke = SUITES.get("toy")().budget(BUDGETS["smoke"]).eval_episodes
    assert list(rows["eval_episodes"][:-1]) == [smoke] * (len(rows) - 1) and rows["eval_episodes"].iloc[-1] == 40


def test_bench_eval_reproduces_the_longer_last_evaluation(trial, capfd):
    results, rows = trial
    last = rows.iloc[-1]
    capfd.readouterr()
    assert main(["eval", "--policy", str(results / json.loads(last.meta)["policy_file"]), "--json"]) == 0
    out = json.loads(capfd.readouterr().out)
    assert out["episodes"] == 40 and out["reproduces_trial"], out
    assert out["normalized_score"] == last.normalized_score


def test_a_negative_final_evaluation_is_one_line(tmp_path, capfd):
    rc = main(["run", "--suite", "toy", "--methods", "dppo", "--budget", "smoke", "--set",
               "budget.final_eval_episodes=-1", "--results", str(tmp_path / "r"), "--dry-run"])
    err = capfd.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "final_eval_episodes" in err[0]
    assert resolve_budget(SUITES.get("toy")(), "smoke", {}).final_eval_episodes == 0
