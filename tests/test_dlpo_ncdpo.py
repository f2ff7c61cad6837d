"""DLPO and NCDPO against independent computations: plain policy-gradient losses, the pretraining
denoising loss, exact replay of noise-conditioned chains, gradients through every denoising step."""

import math

import numpy as np
import pytest
import torch

from bench.pretrain import demo_tensors, get_demos
from bench.seeding import derive_seed
from bench.trial import TrialSpec, build_method
from bench.updates import chain_step_loss
from methods.dlpo import batch_advantages


def _obs(ctx, n, offset=0):
    raw = ctx.env.reset(np.arange(n) + 1000 + offset)
    return ctx.normalizer.obs(torch.as_tensor(raw, dtype=torch.float32))


def _dlpo(task="reach", **over):
    spec = TrialSpec("toy", task, "dlpo", 0, "smoke", tuple(sorted((k, str(v)) for k, v in over.items())))
    return build_method(spec)


def _pairs(method, ctx, n=16):
    """n stored (sample, step) transitions of a rollout chain, with random advantages."""
    g = torch.Generator().manual_seed(3)
    obs = _obs(ctx, n)
    with torch.no_grad():
        out = method.actor.sample(obs, method.sampler, generator=g, timesteps=method.ts)
    S = out.logprob.shape[1]
    j = torch.arange(n) % (S - 1)  # the last stored latent is clamped: leave it out of exactness checks
    b = torch.arange(n)
    adv = torch.randn(n, generator=g)
    return obs, out.chain[b, j], out.chain[b, j + 1], j, out.logprob[b, j], adv, out.actions


def _perturb(module, scale=0.02, seed=11):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * p.abs().mean() * torch.randn(p.shape, generator=g))


def _grads(method, loss):
    method.actor.net.zero_grad()
    loss.backward()
    return [p.grad.clone() for p in method.actor.net.parameters()]


def _independent_logp(method, obs, x, x_next, j):
    """log N(x_next; mean_theta, max(std, 0.1)^2) per element, clamped to [-5, 2], mean over executed steps."""
    mean, std = method.actor.step_dist(x, method.ts[j], method.ts[j + 1], obs, method.sampler)
    std = std.clamp(min=0.1)
    lp = torch.distributions.Normal(mean, std).log_prob(x_next).clamp(-5, 2)
    return lp[:, : method.actor.act_steps].mean(dim=(1, 2))


@pytest.mark.parametrize("pg", ["ppo", "reinforce"])
def test_dlpo_beta0_gradients_equal_plain_policy_gradient(pg):
    method, ctx = _dlpo(demo_coef=0, pg=pg)
    try:
        assert method.demos is None  # beta = 0: no demonstration term at all (DDPO)
        obs, x, x_next, j, old_logp, adv, _ = _pairs(method, ctx)
        _perturb(method.actor.net, 0.3)  # ratios away from 1, so that PPO's clip is exercised
        loss, _ = method.loss(obs, x, x_next, j, old_logp, adv)
        got = _grads(method, loss)
        new = _independent_logp(method, obs, x, x_next, j)
        if pg == "ppo":
            r = torch.exp(new - old_logp)
            assert ((r - 1).abs() > method.cfg.clip).any() and ((r - 1).abs() < method.cfg.clip).any()
            expect = torch.max(-adv * r, -adv * r.clamp(1 - method.cfg.clip, 1 + method.cfg.clip)).mean()
        else:
            expect = -(adv * new).mean()
        torch.testing.assert_close(loss, expect)
        for a, b in zip(got, _grads(method, expect)):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
        assert any(g.abs().sum() > 0 for g in got)
    finally:
        ctx.env.close()


def test_dlpo_demo_term_is_the_pretraining_bc_loss():
    method, ctx = _dlpo(demo_coef=0.5, **{"policy.holdout": 0.1})  # the default trains BC on every demo
    try:
        episodes, _ = get_demos(ctx.suite, ctx.task, ctx.budget.demo_episodes)
        # behaviour cloning's split: a permutation seeded by the trial's pretraining seed, 10% held out
        seed = derive_seed("toy", ctx.task, 0, "pretrain")
        order = np.random.default_rng(seed).permutation(len(episodes))
        n_hold = int(0.1 * len(episodes))
        assert n_hold > 0
        train = [episodes[i] for i in order[n_hold:]]
        obs_d, act_d = demo_tensors(train, ctx.policy_spec, ctx.normalizer)  # the pretraining code's tensors
        assert torch.equal(method.demos[0], obs_d) and torch.equal(method.demos[1], act_d)
        obs_all, _ = demo_tensors(episodes, ctx.policy_spec, ctx.normalizer)
        assert len(obs_d) < len(obs_all)  # the held-out episodes are not trained on
        assert act_d.shape[1:] == method.actor.shape  # chunked with the policy's horizon
        g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
        got = method.demo_loss(g1)
        idx = torch.randint(0, len(obs_d), (min(method.cfg.bc_batch_size, len(obs_d)),), generator=g2)
        torch.testing.assert_close(got, method.actor.bc_loss(obs_d[idx], act_d[idx], g2), rtol=0, atol=0)
        # the total loss is exactly pg + beta * (that bc_loss)
        obs, x, x_next, j, old_logp, adv, _ = _pairs(method, ctx)
        total, st = method.loss(obs, x, x_next, j, old_logp, adv, generator=torch.Generator().manual_seed(9))
        pg, _ = chain_step_loss(method.actor, method.sampler, obs, x, x_next, j, old_logp, adv, method.cfg.clip,
                                method.ts)
        bc = method.demo_loss(torch.Generator().manual_seed(9))
        torch.testing.assert_close(total, pg + 0.5 * bc)
        assert st["bc_loss"] == pytest.approx(bc.item())
    finally:
        ctx.env.close()


def test_dlpo_reward_shaping_weights_logprobs_by_renoising_penalty():
    method, ctx = _dlpo(penalty_mode="reward_shaping", demo_coef=0.3, alpha=2.0)
    try:
        assert method.demos is None
        obs, x, x_next, j, old_logp, adv, a0 = _pairs(method, ctx)
        loss, st = method.loss(obs, x, x_next, j, old_logp, adv, a0, torch.Generator().manual_seed(4))
        g = torch.Generator().manual_seed(4)
        k = method.ts[j]
        eps = torch.randn(a0.shape, generator=g)
        ab = method.actor.alphas_cumprod[k].view(-1, 1, 1)
        with torch.no_grad():
            pen = ((method.actor.net(ab.sqrt() * a0 + (1 - ab).sqrt() * eps, k, obs) - eps) ** 2).mean(dim=(1, 2))
        assert st["penalty"] == pytest.approx(pen.mean().item(), rel=1e-5)
        expect, _ = chain_step_loss(method.actor, method.sampler, obs, x, x_next, j, old_logp,
                                    2.0 * adv - 0.3 * pen, method.cfg.clip, method.ts)
        torch.testing.assert_close(loss, expect)
    finally:
        ctx.env.close()


def test_dlpo_batch_advantage_normalization():
    r = np.array([[1.0, 0.0, 0.5], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(batch_advantages(r, 5.0), (r - r.mean()) / (r.std() + 1e-8))
    assert np.all(batch_advantages(np.ones((2, 3)), 5.0) == 0)


@pytest.mark.parametrize("over", [{"pg": "reinforce", "adv_norm": "batch"}, {"penalty_mode": "reward_shaping"}])
def test_dlpo_variants_train(over):
    method, ctx = _dlpo("bandit", **over)
    try:
        before = [p.clone() for p in method.actor.net.parameters()]
        out = method.train_iteration()
        assert all(math.isfinite(v) for v in out.values())
        assert ctx.counters.grad_steps > 0
        assert any(not torch.equal(a, b) for a, b in zip(before, method.actor.net.parameters()))
    finally:
        ctx.env.close()


# ---------------------------------------------------------------------------------------------
# NCDPO


def _ncdpo(task="reach", **over):
    spec = TrialSpec("toy", task, "ncdpo", 0, "smoke", tuple(sorted((k, str(v)) for k, v in over.items())))
    return build_method(spec)


def test_ncdpo_recomputed_chain_reproduces_executed_actions():
    method, ctx = _ncdpo()
    try:
        executed = []

        def policy_fn(obs):
            chunks, extras = method.rollout_step(obs)
            executed.append(chunks.clone())
            return chunks, extras

        batch = method.collector.collect(policy_fn, 5)
        obs = batch.obs.flatten(0, 1)
        ex = {k: v.flatten(0, 1) for k, v in batch.extras.items()}
        with torch.no_grad():
            out = method.forward_chain(obs, ex["x_init"], ex["noise"])
            logp = method.logprob(obs, ex["x_init"], ex["noise"], ex["x0"])
        torch.testing.assert_close(out.actions, torch.cat(executed), rtol=0, atol=1e-6)
        torch.testing.assert_close(out.x0, ex["x0"], rtol=0, atol=1e-6)
        torch.testing.assert_close(logp, ex["logprob"], rtol=0, atol=1e-5)  # ratio 1 before an update
        assert ex["noise"].shape[1] == method.actor.K and ex["noise"].abs().max() <= 3.0
    finally:
        ctx.env.close()


def test_ncdpo_gradient_flows_through_every_denoising_step(monkeypatch):
    # DPPO's x0 clamp to [-1, 1] legitimately zeroes a step's gradient where every predicted x0 is
    # outside it (the first step from pure noise divides by sqrt(alpha_bar) ~ 0.01): the graph's reach
    # is checked with the clamp off
    import bench.policies.diffusion as diffusion

    unclamped = diffusion.predict_x0
    monkeypatch.setattr(diffusion, "predict_x0", lambda x, eps, ab_t, clamp=True: unclamped(x, eps, ab_t, False))
    method, ctx = _ncdpo()
    try:
        n = 12
        obs = _obs(ctx, n)
        x_init, noise = method.actor.draw_noise(n, method.sampler, torch.Generator().manual_seed(0), method.ts)
        with torch.no_grad():
            x0 = method.forward_chain(obs, x_init, noise).x0
        out_grads: dict[int, float] = {}
        original = method.actor.eps

        def hooked(x, t, obs_, net=None):
            out = original(x, t, obs_, net)
            step = int(t[0])
            out.register_hook(lambda g: out_grads.__setitem__(step, out_grads.get(step, 0.0) + g.abs().sum().item()))
            return out

        method.actor.eps = hooked
        x_init = x_init.clone().requires_grad_(True)
        method.logprob(obs, x_init, noise, x0).sum().backward()
        method.actor.eps = original
        assert x_init.grad is not None and x_init.grad.abs().sum() > 0  # the graph reaches a^K
        assert sorted(out_grads) == list(range(method.actor.K))  # one denoiser call per timestep ...
        assert all(v > 0 for v in out_grads.values())  # ... and each one gets gradient
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in method.actor.net.body.parameters())
    finally:
        ctx.env.close()


def test_ncdpo_micro_batches_accumulate_the_full_minibatch_gradient():
    grads, seen = {}, {}
    for micro in (64, 7):
        method, ctx = _ncdpo(micro_batch=micro)
        try:
            n = 40
            obs = _obs(ctx, n)
            x_init, noise = method.actor.draw_noise(n, method.sampler, torch.Generator().manual_seed(1), method.ts)
            with torch.no_grad():
                x0 = method.forward_chain(obs, x_init, noise).x0
                old = method.logprob(obs, x_init, noise, x0)
            _perturb(method.actor.net)
            adv = torch.randn(n, generator=torch.Generator().manual_seed(2))
            sizes = []
            original = method.actor.eps
            method.actor.eps = lambda x, t, o, net=None, f=original, s=sizes: (s.append(len(x)), f(x, t, o, net))[1]
            method.actor.net.zero_grad()
            st = method.policy_loss_backward(obs, x_init, noise, x0, old, adv)
            method.actor.eps = original
            grads[micro] = [p.grad.clone() for p in method.actor.net.parameters()]
            seen[micro] = (max(sizes), st)
        finally:
            ctx.env.close()
    assert seen[64][0] == 40 and seen[7][0] == 7  # no denoiser call (graph) larger than a micro-batch
    for a, b in zip(grads[64], grads[7]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    assert seen[64][1]["pg_loss"] == pytest.approx(seen[7][1]["pg_loss"], rel=1e-4, abs=1e-7)


def test_ncdpo_iteration_updates_policy_and_critic():
    method, ctx = _ncdpo("bandit")
    try:
        before = [p.clone() for p in list(method.actor.net.parameters()) + list(method.critic.parameters())]
        out = method.train_iteration()
        after = list(method.actor.net.parameters()) + list(method.critic.parameters())
        assert all(math.isfinite(v) for v in out.values())
        assert out["nfe_update"] > 0 and out["nfe_rollout"] > 0
        n_actor = len(list(method.actor.net.parameters()))
        assert any(not torch.equal(a, b) for a, b in zip(before[:n_actor], after[:n_actor]))
        assert any(not torch.equal(a, b) for a, b in zip(before[n_actor:], after[n_actor:]))
    finally:
        ctx.env.close()
