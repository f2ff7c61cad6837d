"""Policy options shared by every method: U-Net denoiser, observation history, chunk overrides."""

import numpy as np
import pytest
import torch

from bench.data import Episode, chunk_dataset
from bench.policies.nets import ACTIVATIONS, DenoiserUNet1D, mlp
from bench.suite import ObsHistory
from bench.trial import TrialSpec, build_method, run_trial
from suites.toy import ToySuite


@pytest.mark.parametrize("Ta", [1, 4, 5, 16])
def test_unet_shapes_and_gradient(Ta):
    net = DenoiserUNet1D(7, Ta, 3, dims=(16, 32, 64))
    x = torch.randn(5, Ta, 3, requires_grad=True)
    y = net(x, torch.randint(0, 20, (5,)), torch.randn(5, 7))
    assert y.shape == (5, Ta, 3)
    y.square().sum().backward()
    assert x.grad.abs().sum() > 0 and all(p.grad is not None for p in net.parameters())


def test_chunk_dataset_history_and_padding():
    obs = np.arange(6, dtype=float)[:, None] * np.ones((1, 2))
    ep = Episode(obs, np.arange(6, dtype=float)[:, None], np.zeros(6), True, True)
    o, a = chunk_dataset([ep], horizon_steps=3, cond_steps=3, stride=2)
    assert o.shape == (6, 6) and a.shape == (6, 3, 1)
    assert o[:, ::2].tolist() == [[0, 0, 0], [0, 0, 1], [0, 0, 2], [0, 1, 3], [0, 2, 4], [1, 3, 5]]
    assert a[:, :, 0].tolist()[-2:] == [[4, 5, 5], [5, 5, 5]]  # padded with the final action, never crossing


def test_obs_history_stacks_decision_points_and_restarts_on_episode_end():
    suite = ToySuite()
    spec = suite.spec("reach").__class__(**{**suite.spec("reach").__dict__, "cond_steps": 2})
    env = ObsHistory(suite.make_env("reach", 3, 0), spec)
    o0 = env.reset(np.array([1, 1, 2]))
    assert o0.shape == (3, 8) and np.array_equal(o0[:, :4], o0[:, 4:])
    res = env.step_chunk(np.full((3, 4, 2), 0.5))
    assert np.array_equal(res.obs[:, :4], o0[:, 4:])  # oldest first: previous decision point
    assert np.array_equal(res.final_obs[:, 4:], env.env.obs) or res.terminated.any()
    bandit = ObsHistory(suite.make_env("bandit", 2, 0), suite.spec("bandit").__class__(
        **{**suite.spec("bandit").__dict__, "cond_steps": 2}))
    bandit.reset()
    r = bandit.step_chunk(np.zeros((2, 1, 2)))  # every bandit episode ends after one step
    assert np.array_equal(r.obs[:, :2], r.obs[:, 2:])


@pytest.mark.parametrize("sets", [
    (("policy.denoiser", "unet"), ("policy.unet_dims", "16,32"), ("policy.horizon_steps", "8")),
    (("policy.cond_steps", "2"),),
])
def test_trial_runs_with_policy_options(sets):
    r = run_trial(TrialSpec("toy", "reach", "dppo", 0, "smoke", sets))
    assert r.ok, r.error
    method, ctx = build_method(TrialSpec("toy", "reach", "dppo", 0, "smoke", sets))
    assert ctx.env.reset().shape[1] == ctx.policy_spec.obs_dim
    ctx.env.close()


def test_evaluate_pads_a_short_last_batch():
    from bench.data import Normalizer
    from bench.rollout import evaluate

    suite = ToySuite()
    env = suite.make_env("bandit", 10, 0)
    norm = Normalizer.from_bounds((-1, -1), (1, 1), 2)
    ids = np.arange(64)
    rets, succ, _ = evaluate(env, norm, lambda o: torch.zeros(o.shape[0], 1, 2), ids)
    assert rets.shape == (64,) and succ.shape == (64,)
    alone, _, _ = evaluate(suite.make_env("bandit", 4, 0), norm, lambda o: torch.zeros(o.shape[0], 1, 2), ids[60:])
    np.testing.assert_array_equal(rets[60:], alone)


@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
@pytest.mark.parametrize("residual", [False, True])
def test_mlp_direct_forward_equals_module_by_module(activation, residual):
    """MLP.forward calls the kernels directly; it must equal nn.Sequential's module-by-module forward bit
    for bit, outputs and gradients."""
    torch.manual_seed(0)
    net = mlp(7, (16, 16, 16), 3, activation, residual)
    x = torch.randn(5, 7)
    fast, slow = net(x), torch.nn.Sequential.forward(net, x)
    assert torch.equal(fast, slow)
    g_fast = torch.autograd.grad(fast.sum(), list(net.parameters()))
    g_slow = torch.autograd.grad(torch.nn.Sequential.forward(net, x).sum(), list(net.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(g_fast, g_slow))


def test_the_harness_moves_every_declared_network():
    """move_nets places what Method.networks() declares: by default every nn.Module attribute; a network
    kept in a list is moved once the method declares it (the meta device stands in for a GPU)."""
    from bench.device import move_nets
    from bench.trial import TrialSpec, build_method

    method, ctx = build_method(TrialSpec("toy", "reach", "reinflow", 0, "smoke"))
    try:
        extra = torch.nn.Linear(2, 2)
        method.extras_list = [extra]
        move_nets(method, "meta")
        assert next(method.critic.parameters()).is_meta and next(method.noise.parameters()).is_meta
        assert next(method.actor.net.parameters()).is_meta and not next(extra.parameters()).is_meta
        method.networks = lambda: {"extra": extra}
        move_nets(method, "meta")
        assert next(extra.parameters()).is_meta
    finally:
        ctx.env.close()
