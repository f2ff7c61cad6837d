"""Diffusion core against independent computations: diffusers' schedulers, closed-form Gaussians."""

import math

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler, DDPMScheduler

from bench.policies.diffusion import (
    DiffusionConfig,
    DiffusionPolicy,
    SamplerConfig,
    cosine_betas,
    ddim_step,
    ddpm_step,
)
from methods.dppo import clip_schedule, denoise_discount

K = 20


def _ab(t_prev, ab):
    return torch.tensor(float(ab[t_prev]) if t_prev >= 0 else 1.0)


def test_cosine_schedule_matches_diffusers_squaredcos():
    ours = cosine_betas(K)
    theirs = DDPMScheduler(num_train_timesteps=K, beta_schedule="squaredcos_cap_v2").betas.double().numpy()
    np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("t", [19, 10, 3, 1, 0])
def test_ddpm_step_equals_diffusers(t):
    betas = cosine_betas(K)
    sch = DDPMScheduler(num_train_timesteps=K, trained_betas=betas.tolist(), variance_type="fixed_small",
                        clip_sample=True, clip_sample_range=1.0, prediction_type="epsilon")
    sch.set_timesteps(K)
    g = torch.Generator().manual_seed(t)
    x, eps = torch.randn(5, 4, 3, generator=g) * 1.5, torch.randn(5, 4, 3, generator=g)
    ab = sch.alphas_cumprod
    theirs = sch.step(eps, t, x, generator=torch.Generator().manual_seed(123)).prev_sample
    mean, std = ddpm_step(x, eps, ab[t], _ab(t - 1, ab))
    noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(123))
    ours = mean + (std * noise if t > 0 else 0)
    torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("eta", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("n_steps", [20, 5])
@pytest.mark.parametrize("eps_from_x0", [True, False])
def test_ddim_step_equals_diffusers(eta, n_steps, eps_from_x0):
    """Both direction terms against diffusers: the noise implied by the clamped x0 (use_clipped_model_output,
    DPPO's DDIM) and the network's own noise (diffusers' default); x0 is clamped on some elements."""
    betas = cosine_betas(K)
    sch = DDIMScheduler(num_train_timesteps=K, trained_betas=betas.tolist(), clip_sample=True,
                        set_alpha_to_one=True, prediction_type="epsilon")
    sch.set_timesteps(n_steps)
    ab = sch.alphas_cumprod
    clamped = 0
    for t in sch.timesteps.tolist():
        t_prev = t - K // n_steps
        g = torch.Generator().manual_seed(t)
        x, eps = torch.randn(6, 4, 2, generator=g) * 1.5, torch.randn(6, 4, 2, generator=g)
        clamped += int(((x - (1 - ab[t]).sqrt() * eps) / ab[t].sqrt()).abs().gt(1).sum())
        theirs = sch.step(eps, t, x, eta=eta, use_clipped_model_output=eps_from_x0,
                          generator=torch.Generator().manual_seed(7)).prev_sample
        mean, std = ddim_step(x, eps, ab[t], _ab(t_prev, ab), eta, eps_from_x0=eps_from_x0)
        ours = mean + std * torch.randn(x.shape, generator=torch.Generator().manual_seed(7)) if eta > 0 else mean
        torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-5)
    assert clamped > 0


def test_ddim_direction_terms_differ_where_x0_is_clamped():
    ab_t, ab_prev = torch.tensor(0.5), torch.tensor(0.9)
    x = torch.tensor([0.1, 3.0, -3.0])  # x0_hat = (x - sqrt(0.5) * 0.2) / sqrt(0.5): inside, above, below [-1, 1]
    eps = torch.full((3,), 0.2)
    a, _ = ddim_step(x, eps, ab_t, ab_prev, 0.0, eps_from_x0=True)
    b, _ = ddim_step(x, eps, ab_t, ab_prev, 0.0, eps_from_x0=False)
    torch.testing.assert_close(a[0], b[0])  # the same up to rounding (the implied noise is recomputed)
    assert ((a[1:] - b[1:]).abs() > 0.1).all()
    implied = (x[1] - ab_t.sqrt() * 1.0) / (1 - ab_t).sqrt()  # the noise that x0 = 1 implies
    torch.testing.assert_close(a[1], ab_prev.sqrt() * 1.0 + (1 - ab_prev).sqrt() * implied)


def _policy(act_steps=3, seed=0):
    torch.manual_seed(seed)
    return DiffusionPolicy(DiffusionConfig(denoising_steps=K, denoiser_dims=(32, 32)), 5, 2, 4, act_steps)


def _saturating_policy():
    """A policy whose noise prediction is a large constant: x0_hat clamps to +1, so the final latent
    lies outside [-1, 1] for about half of the elements (the executed action saturates)."""
    pol = _policy()
    last = [m for m in pol.net.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_(), last.bias.fill_(-5.0)
    return pol


@pytest.mark.parametrize("reduce", ["mean", "sum"])
def test_sampled_step_logprob_is_closed_form_gaussian(reduce):
    pol, sc = _saturating_policy(), SamplerConfig("ddpm", logprob_reduce=reduce)
    obs = torch.randn(8, 5)
    out = pol.sample(obs, sc, generator=torch.Generator().manual_seed(1))
    assert (out.chain[:, -1].abs() > 1).any() and torch.equal(out.actions, out.chain[:, -1].clamp(-1, 1))
    ts = pol.timesteps(sc)
    for j in range(K):  # every step, the last (saturating) one included
        x, x_next = out.chain[:, j], out.chain[:, j + 1]
        mean, std = pol.step_dist(x, ts[j].expand(8), ts[j + 1].expand(8), obs, sc)
        std = torch.clamp(std, min=max(sc.min_sampling_std, sc.min_logprob_std))
        lp = torch.distributions.Normal(mean, std).log_prob(x_next).clamp(-5, 2)[:, :3]
        expect = lp.mean(dim=(1, 2)) if reduce == "mean" else lp.sum(dim=(1, 2))
        torch.testing.assert_close(out.logprob[:, j], expect, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kind", ["ddpm", "ddim", "sde"])
@pytest.mark.parametrize("saturating", [False, True])
def test_recomputed_logprobs_equal_rollout(kind, saturating):
    """Before any update the ratio exp(new - old) of every stored transition is exactly 1, at every
    step including the last, also when the executed actions saturate."""
    pol = _saturating_policy() if saturating else _policy()
    sc = SamplerConfig(kind, steps=None if kind == "ddpm" else 10)
    obs = torch.randn(16, 5)
    out = pol.sample(obs, sc, generator=torch.Generator().manual_seed(2))
    if saturating:
        assert (out.chain[:, -1, :3].abs() > 1).any()
    S = out.logprob.shape[1]
    j = torch.arange(S).repeat(16)
    b = torch.arange(16).repeat_interleave(S)
    new, _, _ = pol.step_logprob(obs[b], out.chain[b, j], out.chain[b, j + 1], j, sc)
    ratio = torch.exp(new - out.logprob[b, j])
    torch.testing.assert_close(ratio, torch.ones_like(ratio), rtol=0, atol=1e-6)


def test_ode_rollout_is_a_deterministic_map_of_its_initial_noise():
    """kind='ode' in a fine-tuning rollout adds no step noise (no min_sampling_std floor): two rollouts
    from the same initial noise with different generators are bitwise identical."""
    pol, sc = _policy(), SamplerConfig("ode", steps=10)
    obs, init = torch.randn(6, 5), torch.randn(6, 4, 2)
    a = pol.sample(obs, sc, generator=torch.Generator().manual_seed(0), init_noise=init, record_logprob=False)
    b = pol.sample(obs, sc, generator=torch.Generator().manual_seed(1), init_noise=init, record_logprob=False)
    assert torch.equal(a.chain, b.chain) and torch.equal(a.actions, b.actions)
    c = pol.sample(obs, sc, generator=torch.Generator().manual_seed(0), init_noise=init + 0.1, record_logprob=False)
    assert not torch.equal(a.actions, c.actions)


def test_eval_sampling_is_near_deterministic_and_in_range():
    pol, sc = _policy(), SamplerConfig("ddpm")
    obs = torch.randn(4, 5)
    a1 = pol.sample(obs, sc, train=False, generator=torch.Generator().manual_seed(0)).actions
    a2 = pol.sample(obs, sc, train=False, generator=torch.Generator().manual_seed(0)).actions
    assert torch.equal(a1, a2) and a1.abs().max() <= 1


def test_stochastic_mask_makes_steps_deterministic():
    pol, sc = _policy(), SamplerConfig("ddim", steps=10, eta=1.0)
    obs = torch.randn(4, 5)
    mask = np.zeros(10, bool)
    init = torch.randn(4, 4, 2)
    a = pol.sample(obs, sc, generator=torch.Generator().manual_seed(0), stochastic_mask=mask, init_noise=init)
    b = pol.sample(obs, sc, generator=torch.Generator().manual_seed(9), stochastic_mask=mask, init_noise=init)
    assert torch.equal(a.actions, b.actions)
    assert torch.all(a.logprob == 0)


def test_dppo_clip_schedule_and_denoise_discount_formulas():
    Kp, base, final = 10, 0.001, 0.01
    got = clip_schedule(Kp, base, final)
    for i in range(Kp):
        expect = base + (final - base) * (math.exp(3 * i / (Kp - 1)) - 1) / (math.exp(3) - 1)
        assert got[i].item() == pytest.approx(expect, rel=1e-6)
    assert clip_schedule(1, base, final).tolist() == pytest.approx([final])
    w = denoise_discount(Kp, 0.99)
    assert [round(v, 6) for v in w.tolist()] == [round(0.99 ** (Kp - 1 - i), 6) for i in range(Kp)]


def test_bc_loss_is_denoising_mse():
    pol = _policy()
    obs, a0 = torch.randn(32, 5), torch.rand(32, 4, 2) * 2 - 1
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    loss = pol.bc_loss(obs, a0, g1)
    k = torch.randint(0, K, (32,), generator=g2)
    noise = torch.randn(a0.shape, generator=g2)
    ab = pol.alphas_cumprod[k].view(-1, 1, 1)
    expect = ((pol.net(ab.sqrt() * a0 + (1 - ab).sqrt() * noise, k, obs) - noise) ** 2).mean()
    torch.testing.assert_close(loss, expect)


def test_bf16_precision_rescoring_matches_rollout_and_stays_close_to_fp32():
    """policy.precision=bf16: re-scoring a stored chain at unchanged weights reproduces the rollout's
    log-probs (ratio 1 within 1e-5, as in fp32), and bf16 noise predictions stay within 2% of fp32's."""
    pol = _policy()
    bf = DiffusionPolicy(DiffusionConfig(denoising_steps=K, denoiser_dims=(32, 32), precision="bf16"), 5, 2, 4, 3)
    bf.load_state_dict(pol.state_dict())
    sc, obs = SamplerConfig("ddpm"), torch.randn(16, 5)
    out = bf.sample(obs, sc, generator=torch.Generator().manual_seed(2))
    j = torch.arange(K).repeat(16)
    b = torch.arange(16).repeat_interleave(K)
    new, _, _ = bf.step_logprob(obs[b], out.chain[b, j], out.chain[b, j + 1], j, sc)
    ratio = torch.exp(new - out.logprob[b, j])
    torch.testing.assert_close(ratio, torch.ones_like(ratio), rtol=0, atol=1e-5)
    x, t = out.chain[b, j], torch.arange(K).flip(0).repeat(16)
    e32, e16 = pol.eps(x, t, obs[b]), bf.eps(x, t, obs[b])
    assert e16.dtype == torch.float32
    assert 0 < (e16 - e32).abs().mean() < 0.02 * e32.abs().mean()
