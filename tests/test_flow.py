"""The flow family: the flow-matching policy and its BC, ReinFlow's noisy chain, FPO's CFM-ratio estimator."""

import math

import numpy as np
import pytest
import torch
from torch.distributions import Normal

from bench.policies.flow import FlowConfig, FlowPolicy
from bench.pretrain import PolicySettings, pretrain
from bench.trial import TrialSpec, build_method
from methods.fpo import fpo_ratio
from methods.reinflow import decayed_max_std
from suites.toy import ToySuite, bandit_modes


def _policy(K=4, grid="euler", seed=0):
    torch.manual_seed(seed)
    return FlowPolicy(FlowConfig(flow_steps=K, flow_dims=(32, 32), time_grid=grid), 3, 2, 4, 4)


def test_time_grids_and_ode_clamps_every_step():
    assert torch.allclose(_policy(4).times(), torch.tensor([0.0, 0.25, 0.5, 0.75]))
    assert torch.allclose(_policy(4, "linspace").times(), torch.tensor([0.0, 1 / 3, 2 / 3, 1.0]))
    p = _policy(4)
    obs = torch.randn(64, 3)
    x0 = 3 * torch.randn(64, 4, 2)
    actions, chain = p.sample(obs, init_noise=x0)
    assert chain.shape == (64, 5, 4, 2) and torch.equal(chain[:, 0], x0) and torch.equal(chain[:, -1], actions)
    with torch.no_grad():
        x = x0
        for i, t in enumerate([0.0, 0.25, 0.5, 0.75]):
            x = (x + 0.25 * p.net(x, torch.full((64,), t), obs)).clamp(-1, 1)
            assert torch.equal(chain[:, i + 1], x)
    assert p.nfe == 64 * 4


def test_cfm_loss_is_the_velocity_regression_on_the_linear_path():
    p = _policy()
    obs, a = torch.randn(5, 3), torch.rand(5, 4, 2) * 2 - 1
    t, eps = torch.rand(5, 3), torch.randn(5, 3, 4, 2)
    got = p.cfm_losses(obs, a, t, eps, executed_only=False)
    for b in range(5):
        for j in range(3):
            xt = t[b, j] * a[b] + (1 - t[b, j]) * eps[b, j]
            v = p.net(xt[None], t[b, j][None], obs[b][None])[0]
            assert torch.allclose(got[b, j], ((v - (a[b] - eps[b, j])) ** 2).mean(), atol=1e-6)
    gen = torch.Generator().manual_seed(3)
    bc = p.bc_loss(obs, a, gen)
    gen.manual_seed(3)
    t1, e1 = torch.rand(5, 1, generator=gen), torch.randn(5, 1, 4, 2, generator=gen)
    assert torch.equal(bc, p.cfm_losses(obs, a, t1, e1, executed_only=False).mean())


def test_bc_flow_policy_reproduces_both_bandit_modes():
    suite = ToySuite()
    settings = PolicySettings().with_overrides({"flow_dims": (128, 128, 128), "early_stopping": False})
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        policy, norm, info, _ = pretrain(suite, "bandit", suite.spec("bandit"), "flow", settings, 4000, 400, seed=0)
    finally:
        torch.set_num_threads(threads)
    assert info["bc_steps"] == 4000
    ctx = np.random.default_rng(1).uniform(-1, 1, (4000, 2))
    with torch.no_grad():
        obs = norm.obs(torch.as_tensor(ctx, dtype=torch.float32))
        a = norm.unact(policy.sample(obs, torch.Generator().manual_seed(0))[0][:, 0]).numpy()
    good, bad = bandit_modes(ctx)
    near_good = (np.linalg.norm(a - good, axis=1) < 0.3).mean()
    near_bad = (np.linalg.norm(a - bad, axis=1) < 0.3).mean()
    # demos: 35% good mode, 65% bad, noise 0.1 (all within 0.3 of their mode); a unimodal policy would
    # put its mass between the modes, one that dropped a mode would leave it empty
    assert near_good > 0.12 and near_bad > 0.4, (near_good, near_bad)
    assert 0.15 < near_good / (near_good + near_bad) < 0.5
    assert near_good + near_bad > 0.6


def _reinflow(task="reach"):
    return build_method(TrialSpec("toy", task, "reinflow", 0, "smoke"))


def test_reinflow_chain_logprob_is_the_closed_form_gaussian_and_rescores_exactly():
    method, ctx = _reinflow()
    try:
        obs = torch.randn(16, ctx.policy_spec.obs_dim)
        with torch.no_grad():
            chain, logp, raw, ent, _ = method.walk(obs)
            K, (Ta, Da) = method.actor.K, method.actor.shape
            expect = Normal(0.0, 1.0).log_prob(chain[:, 0]).sum(dim=(1, 2))
            ent_expect = Normal(0.0, 1.0).entropy() * Ta * Da * torch.ones(16)
            for i in range(K):
                mean = (chain[:, i] + method.actor.net(chain[:, i], method.actor.times()[i].expand(16), obs) / K)
                mean = mean.clamp(-1, 1)
                emb = method.actor.net.time(method.actor.times()[i].expand(16))
                std = method.noise(emb, obs)
                assert (std >= method.cfg.min_std - 1e-6).all() and (std <= method.cfg.max_std + 1e-6).all()
                step = Normal(mean, std)
                expect = expect + step.log_prob(chain[:, i + 1]).sum(dim=(1, 2))
                ent_expect = ent_expect + step.entropy().sum(dim=(1, 2))
            torch.testing.assert_close(raw, expect / ((K + 1) * Ta * Da))
            torch.testing.assert_close(logp, raw.clamp(-1, 1))
            torch.testing.assert_close(ent, ent_expect / ((K + 1) * Ta * Da))
            assert chain[:, -1].abs().max() <= 1  # the executed chunk, stored clamped
            # ratio 1 at theta_old: re-scoring the stored chains gives the rollout's log-probs bit for bit
            assert torch.equal(method.walk(obs, chain)[1], logp)
    finally:
        ctx.env.close()


def test_reinflow_ratio_is_one_at_theta_old_through_the_rollout_path():
    method, ctx = _reinflow()
    try:
        batch = method.collector.collect(method.rollout_step, 4)
        obs, chain = batch.obs.flatten(0, 1), batch.extras["chain"].flatten(0, 1)
        with torch.no_grad():
            new = method.walk(obs, chain)[1]
        torch.testing.assert_close(new, batch.extras["logprob"].flatten(), atol=1e-6, rtol=0)
    finally:
        ctx.env.close()


def test_reinflow_noise_free_chain_is_the_bc_ode_sampler():
    method, ctx = _reinflow()
    try:
        method.noise.set_range(1e-12, 1e-12)
        obs = torch.randn(8, ctx.policy_spec.obs_dim)
        ctx.generator.manual_seed(5)
        with torch.no_grad():
            chain = method.walk(obs)[0]
            ode_actions, ode_chain = method.actor.sample(obs, init_noise=chain[:, 0])
        torch.testing.assert_close(chain, ode_chain, atol=1e-9, rtol=0)
    finally:
        ctx.env.close()


def test_reinflow_noise_bound_schedule():
    hold = [decayed_max_std(i, 100, 0.1, 0.24, 0.35, 0.7) for i in (0, 20, 35)]
    assert hold == [0.24, 0.24, 0.24]
    assert math.isclose(decayed_max_std(100, 100, 0.1, 0.24, 0.35, 0.7), 0.1 + 0.7 * 0.14)
    mid = decayed_max_std(int(35 + 65 / 2), 100, 0.1, 0.24, 0.35, 0.7)
    assert 0.1 + 0.7 * 0.14 < mid < 0.24
    vals = [decayed_max_std(i, 100, 0.1, 0.24, 0.35, 0.7) for i in range(101)]
    assert all(a >= b for a, b in zip(vals, vals[1:]))


def _fpo(mode="averaged"):
    return build_method(TrialSpec("toy", "reach", "fpo", 0, "smoke", overrides=(("ratio_mode", mode),)))


@pytest.mark.parametrize("mode", ["averaged", "per_sample"])
def test_fpo_estimator_is_one_at_theta_old_and_its_gradient_is_the_cfm_gradient(mode):
    method, ctx = _fpo(mode)
    try:
        obs = torch.randn(12, ctx.policy_spec.obs_dim)
        with torch.no_grad():
            _, ex = method.rollout_step(obs)
        new = method.cfm(obs, ex["actions"], ex["t"], ex["eps"])
        log_ratio = fpo_ratio(new, ex["cfm_old"], mode)
        assert torch.equal(log_ratio.exp(), torch.ones_like(log_ratio))  # the stored draws: exactly 1
        adv = torch.randn(12)
        a = adv if mode == "averaged" else adv[:, None].expand_as(log_ratio)
        # unclipped at theta_old, -A r has gradient A * d(l_new)/d(theta) (averaged over draws in the
        # averaged mode): compare with the gradient of the CFM losses themselves, computed independently
        surrogate = -(a * log_ratio.exp()).mean()
        params = list(method.actor.net.parameters())
        got = torch.autograd.grad(surrogate, params)
        losses = method.actor.cfm_losses(obs, ex["actions"], ex["t"], ex["eps"], target=method.cfg.cfm_target)
        weights = adv[:, None].expand_as(losses) / losses.numel()
        want = torch.autograd.grad((weights * losses).sum(), params)
        for g, w in zip(got, want):
            torch.testing.assert_close(g, w, atol=1e-6, rtol=1e-4)
    finally:
        ctx.env.close()


def test_fpo_step_with_positive_advantage_lowers_that_samples_cfm_loss():
    method, ctx = _fpo()
    try:
        obs = torch.randn(1, ctx.policy_spec.obs_dim)
        with torch.no_grad():
            _, ex = method.rollout_step(obs)
        opt = torch.optim.SGD(method.actor.net.parameters(), lr=1e-2)
        for sign in (1.0, -1.0):
            before = method.cfm(obs, ex["actions"], ex["t"], ex["eps"]).mean().item()
            log_ratio = fpo_ratio(method.cfm(obs, ex["actions"], ex["t"], ex["eps"]), ex["cfm_old"], "averaged")
            loss = -(sign * log_ratio.exp()).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            after = method.cfm(obs, ex["actions"], ex["t"], ex["eps"]).mean().item()
            assert (after < before) if sign > 0 else (after > before)
            with torch.no_grad():
                ex["cfm_old"] = method.cfm(obs, ex["actions"], ex["t"], ex["eps"])
    finally:
        ctx.env.close()


def test_fpo_aspo_is_ppo_for_positive_and_spo_for_negative_advantages_and_the_cap_is_straight_through():
    from methods.fpo import aspo_objective, clamp_ste

    ratio = torch.tensor([0.8, 0.97, 1.0, 1.02, 1.3])
    pos, neg, clip = torch.full((5,), 2.0), torch.full((5,), -2.0), 0.05
    ppo = torch.min(ratio * pos, ratio.clamp(1 - clip, 1 + clip) * pos)
    assert torch.equal(aspo_objective(ratio, pos, clip), ppo)  # elementwise, not reduced first
    spo = ratio * neg - 2.0 / (2 * clip) * (ratio - 1) ** 2
    assert torch.equal(aspo_objective(ratio, neg, clip), spo)
    mixed = aspo_objective(ratio, torch.tensor([2.0, -2.0, 2.0, -2.0, 2.0]), clip)
    assert torch.equal(mixed, torch.where(torch.tensor([1, 0, 1, 0, 1]).bool(), ppo, spo))
    x = torch.tensor([1.0, 12.0], requires_grad=True)
    y = clamp_ste(x, 10.0)
    assert y.tolist() == [1.0, 10.0]
    y.sum().backward()
    assert x.grad.tolist() == [1.0, 1.0]  # the capped element still gets its gradient


def test_fpo_safeguards_change_nothing_at_theta_old_and_run():
    over = (("trust_region", "aspo"), ("loss_clamp", "20"), ("log_ratio_cap", "10"), ("ratio_mode", "per_sample"))
    method, ctx = build_method(TrialSpec("toy", "reach", "fpo", 0, "smoke", overrides=over))
    try:
        obs = torch.randn(12, ctx.policy_spec.obs_dim)
        with torch.no_grad():
            _, ex = method.rollout_step(obs)
        loss, st = method.policy_loss(obs, ex, torch.randn(12), torch.arange(12))
        assert st["abs_log_ratio"] == 0.0 and st["clipfrac"] == 0.0 and torch.isfinite(loss)
        assert all(math.isfinite(v) for v in method.train_iteration().values())
    finally:
        ctx.env.close()


def test_fpo_default_loss_is_the_eps_error_t_squared_times_the_velocity_error_on_grid_times():
    """The playground's defaults: output_mode "u_but_supervise_as_eps" (the implied-noise error, t^2 times
    the velocity error in this time convention, computed here from its definition) and t on the grid."""
    method, ctx = _fpo()
    try:
        obs = torch.randn(64, ctx.policy_spec.obs_dim)
        with torch.no_grad():
            _, ex = method.rollout_step(obs)
            actor, a, t, eps = method.actor, ex["actions"], ex["t"], ex["eps"]
            K = actor.K
            assert torch.equal(t * K, (t * K).round()) and t.min() >= 0 and t.max() <= (K - 1) / K
            assert len(torch.unique(t)) == K  # every grid point is drawn (64 x 8 draws)
            B, N = t.shape
            aa = a[:, None].expand(B, N, *actor.shape)
            x_t = t[..., None, None] * aa + (1 - t[..., None, None]) * eps
            v = actor.velocity(x_t.flatten(0, 1), t.flatten(), obs.repeat_interleave(N, 0)).view(B, N, *actor.shape)
            eps_hat = x_t - t[..., None, None] * v  # the noise the predicted velocity implies
            n = actor.act_steps
            eps_err = ((eps_hat - eps) ** 2)[:, :, :n].mean(dim=(2, 3))
            vel_mse = actor.cfm_losses(obs, a, t, eps, target="velocity")
            torch.testing.assert_close(ex["cfm_old"], eps_err, atol=1e-6, rtol=1e-5)
            torch.testing.assert_close(ex["cfm_old"], t**2 * vel_mse, atol=1e-6, rtol=1e-5)
            assert not torch.allclose(ex["cfm_old"], vel_mse)
    finally:
        ctx.env.close()
    old, ctx = build_method(TrialSpec("toy", "reach", "fpo", 0, "smoke", overrides=(
        ("cfm_target", "velocity"), ("t_sampler", "uniform"))))
    try:
        _, ex = old.rollout_step(torch.randn(8, ctx.policy_spec.obs_dim))
        assert len(torch.unique(ex["t"])) == ex["t"].numel()  # continuous U[0, 1)
    finally:
        ctx.env.close()


def test_fpo_per_sample_log_ratio_is_clamped_at_three():
    new, old = torch.tensor([[0.0, 10.0, 1.0]]), torch.tensor([[5.0, 0.0, 1.5]])
    assert fpo_ratio(new, old, "per_sample", 3.0).tolist() == [[3.0, -3.0, 0.5]]
    assert fpo_ratio(new, old, "per_sample", None).tolist() == [[5.0, -10.0, 0.5]]
    method, ctx = _fpo("per_sample")
    try:
        assert method.cfg.per_sample_log_ratio_clip == 3.0
    finally:
        ctx.env.close()


def test_reinflow_noise_bound_after_the_first_iteration_is_the_schedule_at_zero():
    method, ctx = build_method(TrialSpec("toy", "reach", "reinflow", 0, "smoke", overrides=(
        ("max_noise_hold_ratio", 0.0),)))
    try:
        cfg = method.cfg
        method.train_iteration()
        want = decayed_max_std(0, method.planned_iterations(), cfg.min_std, cfg.max_std, 0.0, cfg.max_noise_decay_ratio)
        assert method.max_std == want == cfg.max_std
        method.train_iteration()
        assert method.max_std == decayed_max_std(1, method.planned_iterations(), cfg.min_std, cfg.max_std, 0.0,
                                                 cfg.max_noise_decay_ratio) < cfg.max_std
    finally:
        ctx.env.close()
