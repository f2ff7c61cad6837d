"""Generic contract tests, parametrized over the registries at collection time: a newly registered
method is smoke-tested on every toy task, a newly registered suite gets the spec checks."""

from __future__ import annotations

import math

import pytest
import torch

from bench import check, numerics
from bench.config import get_budget
from bench.errors import UserError
from bench.method import COMMON_SAMPLERS
from bench.overrides import config_hash
from bench.registry import METHODS, SUITES
from bench.trial import TrialSpec, build_method, run_trial

METHOD_NAMES = METHODS.names()
SUITE_NAMES = SUITES.names()
TOY_TASKS = tuple(SUITES.get("toy").tasks)
# Determinism costs a fresh pretraining per method: run it on the toy task with the longest episodes
# (multi-step episodes, terminations, truncations and carry-over between iterations); smoke runs all.
LONGEST_TOY_TASK = max(TOY_TASKS, key=lambda t: SUITES.get("toy")().spec(t).max_episode_steps)

_smoke_runs: dict[tuple[str, str], dict] = {}


def _smoke(method: str, task: str):
    """One smoke trial per (method, toy task), shared by the tests below."""
    if (method, task) not in _smoke_runs:
        _smoke_runs[method, task] = run_trial(TrialSpec("toy", task, method, 0, "smoke"))
    return _smoke_runs[method, task]


# ---------------------------------------------------------------------------------------------
# methods x toy tasks


@pytest.mark.parametrize("task", TOY_TASKS)
@pytest.mark.parametrize("method", METHOD_NAMES)
def test_smoke_trial(method, task):
    result = _smoke(method, task)
    assert result.ok, result.error
    recs = result.records
    budget = SUITES.get("toy")().budget(get_budget("smoke"))
    assert len(recs) >= 2
    assert recs[0]["env_steps"] == 0 and recs[0]["iteration"] == 0 and recs[0]["grad_steps"] == 0
    assert recs[-1]["env_steps"] >= budget.env_steps
    # no method's scored evaluation is past the budget by more than one vector step
    cfg = METHODS.get(method).Config(**result.meta["config"])
    act_steps = SUITES.get("toy")().spec(task).act_steps
    assert recs[-1]["env_steps"] <= budget.env_steps + METHODS.get(method).n_envs(cfg) * act_steps
    assert all(r["eval_sampler"] == METHODS.get(method).eval_sampler for r in recs)
    assert [r["eval_index"] for r in recs] == list(range(len(recs)))
    steps = [r["env_steps"] for r in recs]
    iters = [r["iteration"] for r in recs]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)
    assert iters == sorted(iters) and len(set(iters)) == len(iters)
    # group methods may skip every update on a task whose groups all tie, so no grad_steps > 0 here
    assert [r["grad_steps"] for r in recs] == sorted(r["grad_steps"] for r in recs)
    assert recs[-1]["nfe"] > 0
    common = COMMON_SAMPLERS[METHODS.get(method).policy_family]
    for r in recs:  # every row is scored under the method's own sampler and under its family's common one
        assert r["common_sampler"] == common and math.isfinite(r["common_score"])
        if r["eval_sampler"] == common:
            assert (r["common_score"], r["common_success_rate"]) == (r["normalized_score"], r["success_rate"])
        assert r["eval_episodes"] == budget.eval_episodes
        assert 0.0 <= r["success_rate"] <= 1.0
        assert all(math.isfinite(r[k]) for k in ("return_mean", "return_std", "normalized_score", "wall_s"))
        assert all(math.isfinite(v) for v in r["metrics"].values())
    assert recs[-1]["metrics"], "train_iteration returned no metrics"
    spec = TrialSpec("toy", task, method, 0, "smoke")
    assert result.meta["config_hash"] == config_hash(spec)
    assert result.meta["device"] == "cpu"  # the device a trial's networks ran on is recorded
    # what the numbers depend on beyond the config: the machine, the kernels' paths, the start's weights
    assert result.meta["numerics"] == numerics.fingerprint()
    if result.meta["pretrain"].get("init") != "scratch":
        assert len(result.meta["pretrain"]["weights_sha256"]) == 64



@pytest.mark.parametrize("task", SUITES.get("toy").tasks)
def test_the_common_sampler_scores_a_shared_checkpoint_alike_under_every_method(task):
    """MixGRPO evaluates with its ODE; under the common sampler its start (the shared checkpoint, the
    same states and noise) scores exactly what GRPO's own DDPM evaluation gives it."""
    grpo, mix = _smoke("grpo", task).records[0], _smoke("mix_grpo", task).records[0]
    assert (mix["eval_sampler"], grpo["eval_sampler"], mix["common_sampler"]) == ("ode", "ddpm", "ddpm")
    assert (mix["common_score"], mix["common_return_mean"]) == (grpo["normalized_score"], grpo["return_mean"])

@pytest.mark.parametrize("task", SUITES.get("toy").tasks)
@pytest.mark.parametrize(("method", "peer"), [("sac", "gaussian_ppo"), ("qsm", "grpo"), ("rsm", "grpo")])
def test_an_off_policy_method_starts_from_the_shared_checkpoint_as_its_on_policy_peer(method, peer, task):
    """SAC's actor is the BC Gaussian (its deterministic action the BC mean), QSM's the BC denoiser and RSM's
    EMA policy a copy of it: their step-0 evaluations are their on-policy peers', to the bit."""
    a, b = _smoke(method, task).records[0], _smoke(peer, task).records[0]
    assert (a["normalized_score"], a["return_mean"]) == (b["normalized_score"], b["return_mean"])


@pytest.mark.parametrize("task", [LONGEST_TOY_TASK])
@pytest.mark.parametrize("method", METHOD_NAMES)
def test_trial_deterministic(method, task, tmp_path, monkeypatch):
    """A run that builds demos and pretrains in an empty cache agrees bit for bit (but for wall-clock
    time) with the session's smoke run of the same spec, which found them cached (or built them)."""
    second = _smoke(method, task)
    monkeypatch.setenv("DIFFRL_BENCH_CACHE", str(tmp_path))
    first = run_trial(TrialSpec("toy", task, method, 0, "smoke"))
    assert first.ok, first.error
    assert any((tmp_path / "policies").rglob("*.pt")), "the fresh run should have written a checkpoint"
    assert second.ok, second.error
    assert check.untimed(first.records) == check.untimed(second.records)
    assert first.meta == second.meta


@pytest.mark.parametrize("task", TOY_TASKS)
@pytest.mark.parametrize("method", METHOD_NAMES)
def test_checkpoint_roundtrip(method, task):
    check.method_checkpoint_roundtrip(method, task)


@pytest.mark.parametrize("method", METHOD_NAMES)
def test_method_declares_contract(method):
    check.method_contract(method)


# ---------------------------------------------------------------------------------------------
# suites


@pytest.mark.parametrize("suite_name", SUITE_NAMES)
def test_suite_spec_consistent(suite_name):
    check.suite_spec(suite_name)


@pytest.mark.parametrize("suite_name", SUITE_NAMES)
def test_resolve_tasks(suite_name):
    suite = SUITES.get(suite_name)()
    first = suite.tasks[0]
    assert suite.resolve_tasks(None) == list(suite.default_tasks)
    assert suite.resolve_tasks("all") == list(suite.tasks)
    assert suite.resolve_tasks(f" {first} ,{first}") == [first]
    with pytest.raises(UserError) as err:
        suite.resolve_tasks(f"{first},{first}x")
    msg = str(err.value)
    assert f"{first}x" in msg and suite_name in msg and f"Did you mean {first!r}" in msg
    with pytest.raises(UserError) as err:
        suite.resolve_tasks("qqqqqqqqqq")
    assert "Did you mean" not in str(err.value) and all(t in str(err.value) for t in suite.tasks)
    with pytest.raises(UserError):
        suite.resolve_tasks(" , ")


@pytest.mark.parametrize("suite_name", SUITE_NAMES)
def test_suite_smoke_trial(suite_name):
    suite = SUITES.get(suite_name)()
    method = "gaussian_ppo" if "gaussian_ppo" in METHOD_NAMES else METHOD_NAMES[0]
    task = suite.default_tasks[0]
    result = _smoke(method, task) if suite_name == "toy" else run_trial(TrialSpec(suite_name, task, method, 0, "smoke"))
    assert result.ok, result.error


@pytest.mark.parametrize("suite_name", SUITE_NAMES)
def test_suite_env_contract(suite_name):
    """Identical state ids give bitwise-identical starts, across env instances and seeds (every task of
    the toy suite; the first default task of the others, whose envs take ~1 s each to build)."""
    suite = SUITES.get(suite_name)()
    check.suite_env_contract(suite_name, list(suite.tasks) if suite_name == "toy" else None)


def test_public_api_names_resolve():
    import bench

    for name in bench.__all__:
        assert getattr(bench, name) is not None, name
    from bench import GroupMethod, Method, register_method  # noqa: F401 - the plug-in author's imports


def test_collected_batches_are_ordinary_tensors_a_loss_can_be_built_on():
    """A plug-in's loss on batch.obs.flatten(0, 1) must train (inference tensors cannot be saved for backward)."""

    from bench.trial import TrialSpec, build_method

    method, ctx = build_method(TrialSpec("toy", "bandit", "gaussian_ppo", 0, "smoke"))
    batch = ctx.step_collector().collect(lambda o: (torch.zeros(len(o), *ctx.policy.shape), {}), 2)
    net = torch.nn.Linear(batch.obs.shape[-1], 1)
    net(batch.obs.flatten(0, 1)).pow(2).mean().backward()
    assert net.weight.grad is not None and not batch.obs.is_inference()
    ctx.env.close()


@pytest.mark.parametrize("method", METHOD_NAMES)
def test_every_method_attribute_is_checkpointed_or_declared_transient(method):
    """An attribute a checkpoint misses would make a resumed trial diverge: each one is saved by
    state_dict(), is the shared policy, or is declared in `transient` (rebuilt by __init__)."""
    m, ctx = build_method(TrialSpec("toy", "bandit", method, 0, "smoke"))
    m.train_iteration()  # attributes created on the first iteration count too
    saved = m.state_dict()
    left = [k for k, v in vars(m).items()
            if k not in ("ctx", "cfg") and k not in saved and v is not ctx.policy and k not in m.transient]
    assert not left, f"{method}: {left} are neither checkpointed nor declared transient"
    ctx.env.close()
