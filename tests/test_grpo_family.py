"""GRPO, MixGRPO and Neighbor GRPO: group resets, advantages, window schedule, noise, KL, NFE."""

import numpy as np
import pytest
import torch

from bench.advantage import group_advantages
from bench.groups import first_chunk_diversity
from bench.trial import TrialSpec, build_method
from methods.mix_grpo import flash_timesteps, window_start
from methods.neighbor_grpo import candidate_logits, perturbed_noise


@pytest.mark.parametrize("task", ["bandit", "reach"])
def test_group_members_start_bitwise_identical(task):
    method, ctx = build_method(TrialSpec("toy", task, "grpo", 0, "smoke"))
    G = method.cfg.group_size
    ids = ctx.next_group_states(method.cfg.n_groups, G, iteration=3)
    obs = ctx.env.reset(ids).reshape(method.cfg.n_groups, G, -1)
    assert np.array_equal(obs, np.broadcast_to(obs[:, :1], obs.shape))
    assert len(np.unique(obs[:, 0], axis=0)) == method.cfg.n_groups  # groups differ
    again = ctx.env.reset(ids).reshape(method.cfg.n_groups, G, -1)
    assert np.array_equal(obs, again)


def test_advantage_modes_match_formulas():
    rng = np.random.default_rng(0)
    r = rng.normal(size=(5, 6))
    r[2] = 1.5  # a zero-variance group
    c = r - r.mean(1, keepdims=True)
    adv, degenerate = group_advantages(r, "std", clip=100)
    assert degenerate.tolist() == [False, False, True, False, False]
    np.testing.assert_allclose(adv[~degenerate], (c / (r.std(1, keepdims=True) + 1e-8))[~degenerate])
    assert np.all(adv[2] == 0)
    np.testing.assert_allclose(group_advantages(r, "none", clip=100)[0], c)
    np.testing.assert_allclose(group_advantages(r, "global_std", clip=100)[0][~degenerate],
                               (c / (r.std() + 1e-8))[~degenerate])
    q2 = group_advantages(r, "quasi_norm", p=2.0, clip=100)[0]
    np.testing.assert_allclose(q2[~degenerate], adv[~degenerate], rtol=1e-6)
    q = group_advantages(r, "quasi_norm", p=0.8, clip=100)[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        expect = np.sqrt(6) * c / (np.abs(c) ** 0.8).sum(1, keepdims=True) ** (1 / 0.8)
    np.testing.assert_allclose(q[~degenerate], expect[~degenerate], rtol=1e-6)
    assert np.abs(group_advantages(r * 100, "none", clip=5.0)[0]).max() <= 5.0


def test_mix_grpo_window_schedule():
    S, w = 20, 4
    starts = [window_start("progressive", it, S, w, 1, 25, 0, 0) for it in range(0, 25 * 17, 25)]
    # advances every tau iterations, rolls back past the end; the window never reaches the last step
    assert starts == list(range(16)) + [0]
    assert max(starts) + w - 1 == S - 2
    assert [window_start("progressive", it, S, w, 2, 3, 0, 0) for it in (0, 2, 3, 6, 24, 27)] == [0, 0, 2, 4, 0, 2]
    assert window_start("frozen", 99, S, w, 1, 25, 5, 0) == 5
    rand = [window_start("random", it, S, w, 1, 25, 0, 7) for it in range(50)]
    assert min(rand) >= 0 and max(rand) <= S - 1 - w and len(set(rand)) > 5
    assert rand == [window_start("random", it, S, w, 1, 25, 0, 7) for it in range(50)]


def test_mix_grpo_trains_only_the_window():
    method, ctx = build_method(TrialSpec("toy", "bandit", "mix_grpo", 0, "smoke",
                                         (("window_tau", "1"), ("window_size", "3"))))
    for it in range(3):
        method.iteration = it
        ts, mask = method.sampling_plan()
        assert np.flatnonzero(mask).tolist() == [it, it + 1, it + 2]
        assert len(ts) == 21
    out = method.train_iteration()
    assert out["trained_steps"] == 3


def test_mix_grpo_flash_compresses_post_window_steps():
    ts = torch.arange(19, -2, -1)
    f = flash_timesteps(ts, end=6, compress=0.4)
    assert f[:7].tolist() == ts[:7].tolist() and f[-1] == -1
    assert len(f) - 1 == 6 + round(14 * 0.4)
    assert torch.all(f[1:] < f[:-1])


def test_neighbor_noise_keeps_unit_variance():
    g = torch.Generator().manual_seed(0)
    base = torch.randn(2000, 4, 3, generator=g)
    x = perturbed_noise(base, 8, 0.3, g)
    assert x.shape == (16000, 4, 3)
    assert abs(x.var().item() - 1) < 0.02 and abs(x.mean().item()) < 0.02
    within = x.view(2000, 8, -1)
    corr = torch.corrcoef(torch.stack([within[:, 0].flatten(), within[:, 1].flatten()]))[0, 1]
    assert abs(corr.item() - 0.91) < 0.02  # members share base noise: corr = 1 - sigma^2


def test_neighbor_candidate_softmax_masks_dead_members():
    pred = torch.zeros(2, 2, 1)
    cands = torch.tensor([0.0, 1.0, 2.0]).view(1, 3, 1, 1).expand(2, 3, 2, 1)  # every element at distance 0, 1, 2
    alive = torch.tensor([[True, True, False], [True, True, True]])
    lp = candidate_logits(pred, cands, alive, temperature=1.0, reduce="mean")
    assert lp[0, 2] < -1e8
    torch.testing.assert_close(lp[0, :2].exp(), torch.softmax(torch.tensor([0.0, -1.0]), 0))
    torch.testing.assert_close(lp[1].exp(), torch.softmax(torch.tensor([0.0, -1.0, -4.0]), 0))


def test_grpo_kl_zero_at_reference_then_positive():
    method, ctx = build_method(TrialSpec("toy", "bandit", "grpo", 0, "smoke", (("kl_coef", "0.05"),)))
    obs = torch.randn(32, ctx.policy_spec.obs_dim)
    x = torch.randn(32, *method.actor.shape)
    ts = method.actor.timesteps(method.sampler)
    j = torch.arange(32) % 20

    def kl():
        with torch.no_grad():
            m, s = method.actor.step_dist(x, ts[j], ts[j + 1], obs, method.sampler)
            r, _ = method.actor.step_dist(x, ts[j], ts[j + 1], obs, method.sampler, True, method.reference)
            s = s.clamp(min=0.1)
            return (((m - r) ** 2) / (2 * s**2)).mean().item()

    assert kl() == 0.0
    out = method.train_iteration()
    assert out["kl_ref"] >= 0
    assert kl() > 0


def test_nfe_per_iteration_mix_and_neighbor_cheaper_than_grpo():
    nfe = {}
    for name in ("grpo", "mix_grpo", "neighbor_grpo"):
        method, ctx = build_method(TrialSpec("toy", "bandit", name, 0, "smoke"))
        out = method.train_iteration()
        nfe[name] = out["nfe_rollout"] + out["nfe_update"]
    assert nfe["mix_grpo"] < nfe["grpo"] and nfe["neighbor_grpo"] < nfe["grpo"]


def test_diversity_metric():
    x = torch.zeros(4, 1, 2)
    x[1, 0, 0] = 3.0  # group 0: distance 3 between its two members; group 1 identical
    assert first_chunk_diversity(x, 2) == pytest.approx(1.5)


def test_neighbor_rollouts_are_deterministic_ode_maps_of_the_perturbed_noise():
    """Neighbor GRPO's only exploration is the initial-noise perturbation: the same initial noises give
    bitwise-identical action chunks whatever the generator's state, different ones do not."""
    method, ctx = build_method(TrialSpec("toy", "reach", "neighbor_grpo", 0, "smoke"))
    obs = torch.as_tensor(ctx.env.reset(), dtype=torch.float32)
    x_K = torch.randn(len(obs), *method.actor.shape, generator=torch.Generator().manual_seed(3))
    a = method.actor.sample(obs, method.sampler, generator=torch.Generator().manual_seed(0), init_noise=x_K,
                            record_logprob=False)
    b = method.actor.sample(obs, method.sampler, generator=torch.Generator().manual_seed(1), init_noise=x_K,
                            record_logprob=False)
    assert torch.equal(a.chain, b.chain) and torch.equal(a.actions, b.actions)
    c = method.actor.sample(obs, method.sampler, generator=torch.Generator().manual_seed(0),
                            init_noise=perturbed_noise(x_K[:1], len(obs), 0.3, torch.Generator().manual_seed(4)),
                            record_logprob=False)
    assert len(torch.unique(c.actions.flatten(1), dim=0)) == len(obs)  # perturbed members differ
    ctx.env.close()


@pytest.mark.parametrize("method", ["grpo", "mix_grpo", "neighbor_grpo", "dlpo", "ncdpo"])
@pytest.mark.parametrize("mode", ["from_x0", "raw"])
def test_ddim_direction_term_reaches_the_rollout_and_evaluation_samplers(method, mode):
    """`ddim_eps` (the DDIM/ODE direction term) is what the method's rollout sampler and, for the ODE-evaluated
    methods, its evaluation sampler use; the default is the noise implied by the clamped x0 (DPPO's DDIM)."""
    over = () if mode == "from_x0" else (("ddim_eps", "raw"),)
    m, _ = build_method(TrialSpec("toy", "reach", method, 0, "smoke", over))
    assert m.sampler.ddim_eps == mode
    if method in ("mix_grpo", "neighbor_grpo"):
        assert m.eval_parts().sampler.kind == "ode" and m.eval_parts().sampler.ddim_eps == mode


@pytest.mark.parametrize("steps", ["all", "first"])
def test_neighbor_train_env_steps_selects_the_chunks_trained(steps):
    """`train_env_steps=first` trains only each episode's first chunk (where the group shares one observation);
    `all` (the default) trains every live chunk of a group with two or more live members."""
    over = () if steps == "all" else (("train_env_steps", "first"),)
    m, ctx = build_method(TrialSpec("toy", "reach", "neighbor_grpo", 0, "smoke", over))
    alive = torch.ones(3, m.cfg.n_groups, m.cfg.group_size, dtype=torch.bool)
    alive[2, 0, 1:] = False  # one live member left: no softmax to train
    t = m._items(alive)[:, 0]
    assert len(t) and (t == 0).any()
    assert bool((t == 0).all()) == (steps == "first")
    if steps == "all":
        assert set(t.tolist()) == {0, 1, 2}
    ctx.env.close()
