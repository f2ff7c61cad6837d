"""Defaults and conventions checked value by value against each method's reference code (the third
fidelity review): each test fails on the harness as it was before that review."""

import math

import numpy as np
import pytest
import torch
from torch.distributions import Normal

from bench.advantage import group_advantages
from bench.groups import GroupBatch
from bench.overrides import trial_config
from bench.policies.diffusion import DiffusionConfig, DiffusionPolicy, SamplerConfig
from bench.policies.nets import ResidualMLP
from bench.trial import TrialSpec, build_method
from bench.updates import minibatches

MANIPULATION = [("metaworld", "pick-place-v3"), ("robosuite", "Lift")]


def _cfg(suite, task, method, budget="quick"):
    return trial_config(TrialSpec(suite, task, method, 0, budget))[3]


@pytest.mark.parametrize("suite,task", MANIPULATION)
def test_manipulation_presets_follow_the_references(suite, task):
    assert _cfg(suite, task, "reinflow").noise_dims == (128, 128)  # ReinFlow's robomimic state config
    # n_critic_warmup_itr 2 with iteration 0 an evaluation only: one critic-only update
    for m in ("dppo", "gaussian_ppo", "ncdpo", "reinflow", "fpo"):
        assert _cfg(suite, task, m).critic_warmup_iters == 1, m


def test_a_critic_warmup_iteration_leaves_the_actor_unchanged_and_the_next_trains_it():
    method, ctx = build_method(TrialSpec("toy", "reach", "dppo", 0, "smoke", (("critic_warmup_iters", "1"),)))
    try:
        snap = lambda: [p.detach().clone() for p in method.actor.net.parameters()]  # noqa: E731
        start, critic0 = snap(), [p.detach().clone() for p in method.critic.parameters()]
        method.train_iteration()
        assert all(torch.equal(a, b) for a, b in zip(start, snap()))
        assert not all(torch.equal(a, b.detach()) for a, b in zip(critic0, method.critic.parameters()))
        method.train_iteration()
        assert not all(torch.equal(a, b) for a, b in zip(start, snap()))
    finally:
        ctx.env.close()


def test_diffusion_logprob_floors_the_natural_std_at_min_logprob_std_only():
    torch.manual_seed(0)
    policy = DiffusionPolicy(DiffusionConfig(denoising_steps=5, denoiser_dims=(32, 32, 32)), 3, 2, 4, 3)
    sc = SamplerConfig("ddpm", min_sampling_std=0.2, min_logprob_std=0.05)
    obs = torch.randn(6, 3)
    with torch.no_grad():
        out = policy.sample(obs, sc, train=True, generator=torch.Generator().manual_seed(1))
        ts, S = out.timesteps, out.logprob.shape[1]
        x, x_next = out.chain[:, S - 1], out.chain[:, S]
        mean, natural = policy.step_dist(x, ts[S - 1].expand(6), ts[S].expand(6), obs, sc, True)
        assert natural.max() < 0.05  # the last DDPM step's own std lies below both floors
        want = Normal(mean, 0.05).log_prob(x_next).clamp(-5, 2)[:, :3].mean(dim=(1, 2))
        torch.testing.assert_close(out.logprob[:, -1], want)
        j = torch.full((6,), S - 1)
        rescored, _, sampling_std = policy.step_logprob(obs, x, x_next, j, sc)
        torch.testing.assert_close(rescored, want)
        assert torch.all(sampling_std == 0.2)  # draws keep the sampling floor


def test_dppo_family_drops_the_partial_last_minibatch_and_reinflow_keeps_it():
    g = torch.Generator().manual_seed(0)
    assert [len(p) for p in minibatches(25, 10, 2, g, drop_last=True)] == [10, 10] * 2
    assert [len(p) for p in minibatches(25, 10, 1, g)] == [10, 10, 5]
    assert [len(p) for p in minibatches(7, 10, 1, g, drop_last=True)] == [7]  # max(1, n // size), as DPPO
    for m in ("dppo", "gaussian_ppo", "ncdpo"):
        assert _cfg("metaworld", "pick-place-v3", m).drop_partial_minibatch, m
    method, ctx = build_method(TrialSpec("toy", "reach", "dppo", 0, "smoke", (("batch_size", "7"),)))
    try:
        n, cfg = 10, method.cfg
        sizes = [len(p) for p in method.minibatch_indices(n)]
        total = n * cfg.ft_denoising_steps
        assert sizes == [7] * (total // 7) * cfg.update_epochs
    finally:
        ctx.env.close()
    reinflow, ctx = build_method(TrialSpec("toy", "reach", "reinflow", 0, "smoke", (("batch_size", "7"),)))
    try:
        sizes = [len(p) for p in reinflow.minibatch_indices(10)]
        assert sizes[-1] == (10 * reinflow.cfg.repeat_samples) % 7
    finally:
        ctx.env.close()


def test_gaussian_std_is_one_per_action_dimension():
    method, ctx = build_method(TrialSpec("toy", "reach", "gaussian_ppo", 0, "smoke"))
    try:
        act_dim = ctx.policy_spec.act_dim
        assert method.actor.log_std.shape == (act_dim,)
        assert torch.allclose(method.actor.std(), torch.full((act_dim,), method.cfg.std_init))
    finally:
        ctx.env.close()


def test_dppo_residual_mlp_is_the_pre_activation_block():
    torch.manual_seed(0)
    net = ResidualMLP(5, (8, 8, 8), 2, "mish")
    x = torch.randn(4, 5)
    blk = net.blocks[0]
    h = net.inp(x)  # no activation after the first layer
    act = torch.nn.functional.mish
    h = h + blk.linears[1](act(blk.linears[0](act(h))))
    torch.testing.assert_close(net(x), net.out(h))  # and none before the output layer
    assert len(net.blocks) == 1 and len(ResidualMLP(5, (8,) * 5, 2).blocks) == 2
    with pytest.raises(ValueError, match="equal widths"):
        ResidualMLP(5, (8, 16, 8), 2)
    for m in ("dppo", "gaussian_ppo", "ncdpo", "reinflow"):
        method, ctx = build_method(TrialSpec("toy", "reach", m, 0, "smoke"))
        try:
            assert isinstance(method.critic.net, ResidualMLP), m
            assert isinstance(method.actor.net.body if m != "gaussian_ppo" else method.critic.net, ResidualMLP)
        finally:
            ctx.env.close()


def test_group_std_is_population_for_grpo_and_unbiased_for_mix_grpo():
    scores = np.array([[0.0, 1.0, 1.0, 3.0]])
    pop, _ = group_advantages(scores, "std", clip=10)
    unb, _ = group_advantages(scores, "std", clip=10, ddof=1)
    t = torch.tensor(scores[0])
    np.testing.assert_allclose(unb[0], ((t - t.mean()) / (t.std() + 1e-8)).numpy(), rtol=1e-12)
    np.testing.assert_allclose(pop[0] / unb[0], math.sqrt(4 / 3))
    assert _cfg("toy", "reach", "grpo", "smoke").adv_std == "population"  # Flow-GRPO's np.std
    assert _cfg("toy", "reach", "mix_grpo", "smoke").adv_std == "unbiased"  # MixGRPO's Tensor.std()


def test_dlpo_takes_its_demonstration_step_when_every_group_is_degenerate(monkeypatch):
    import bench.grouppg as grouppg

    real = grouppg.group_rollout

    def degenerate(*args, **kwargs):
        b = real(*args, **kwargs)
        return GroupBatch(b.episodes, np.ones_like(b.scores), np.zeros_like(b.advantages),
                          np.ones_like(b.degenerate), b.diversity)

    monkeypatch.setattr(grouppg, "group_rollout", degenerate)
    method, ctx = build_method(TrialSpec("toy", "reach", "dlpo", 0, "smoke"))
    try:
        before = [p.detach().clone() for p in method.actor.net.parameters()]
        steps0 = ctx.counters.grad_steps
        out = method.train_iteration()
        assert ctx.counters.grad_steps - steps0 == method.cfg.update_epochs
        assert out["bc_loss"] > 0 and out["pg_loss"] == 0.0
        assert not all(torch.equal(a, b) for a, b in zip(before, method.actor.net.parameters()))
    finally:
        ctx.env.close()
    beta0, ctx = build_method(TrialSpec("toy", "reach", "dlpo_beta0", 0, "smoke"))
    try:
        steps0 = ctx.counters.grad_steps
        beta0.train_iteration()
        assert ctx.counters.grad_steps == steps0  # no demonstration term: nothing to step
    finally:
        ctx.env.close()
