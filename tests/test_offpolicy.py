"""The off-policy family: the replay buffer, the template's schedule (warm-up, updates per transition,
truncations bootstrapped), the SAC pieces against their definitions, and DSRL's steering (a frozen base
policy, the deterministic DDIM it steers, the evaluation it exports)."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from bench.cli import main
from bench.export import act_with
from bench.policies.diffusion import DiffusionConfig, DiffusionPolicy, SamplerConfig
from bench.policies.sac import QEnsemble, SquashedGaussian, Temperature, polyak, squashed_sample
from bench.replay import ReplayBuffer
from bench.trial import TrialSpec, build_method


def _rows(n: int, start: int = 0):
    i = torch.arange(start, start + n, dtype=torch.float32)
    return i[:, None].repeat(1, 3), i[:, None, None].repeat(1, 2, 2), i, i[:, None].repeat(1, 3) + 0.5, i % 2 == 0


def test_replay_buffer_keeps_the_newest_rows_and_resumes_the_same_draws():
    buf = ReplayBuffer(5, 3, (2, 2))
    buf.add(*_rows(3))
    buf.add(*_rows(4, start=3))  # wraps: rows 2..6 are held
    assert len(buf) == 5 and buf.added == 7
    assert sorted(buf.state_dict()["reward"].tolist()) == [2.0, 3.0, 4.0, 5.0, 6.0]
    buf.add(*_rows(12, start=7))  # more rows than the ring holds: the last 5
    assert sorted(buf.state_dict()["reward"].tolist()) == [14.0, 15.0, 16.0, 17.0, 18.0]
    twin = ReplayBuffer(5, 3, (2, 2))
    twin.load_state_dict(copy.deepcopy(buf.state_dict()))
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    a, b = buf.sample(8, g1), twin.sample(8, g2)
    for k in ReplayBuffer.FIELDS:
        assert torch.equal(getattr(a, k), getattr(b, k)), k
    assert torch.equal(a.next_obs, a.obs + 0.5) and torch.equal(a.act[:, 0, 0], a.reward)  # rows stay whole
    buf.add(*_rows(1, start=19)), twin.add(*_rows(1, start=19))
    assert torch.equal(buf.state_dict()["reward"], twin.state_dict()["reward"])


def test_squashed_gaussian_logprob_is_the_change_of_variables_density():
    torch.manual_seed(0)
    mu, log_std = torch.randn(6, 4), torch.randn(6, 4) * 0.3
    a, logp = squashed_sample(mu, log_std, torch.Generator().manual_seed(1))
    u = torch.atanh(a.clamp(-1 + 1e-6, 1 - 1e-6))
    ref = torch.distributions.Normal(mu, log_std.exp()).log_prob(u).sum(-1) - torch.log(1 - a**2 + 1e-6).sum(-1)
    assert torch.allclose(logp, ref, atol=1e-3)
    actor = SquashedGaussian(3, 4, (8,))
    assert actor.mode(torch.zeros(2, 3)).abs().max() < 1


def test_polyak_and_temperature_follow_sb3():
    src, tgt = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    before = copy.deepcopy(tgt.state_dict())
    polyak(tgt, src, 0.005)
    assert torch.allclose(tgt.weight, 0.995 * before["weight"] + 0.005 * src.weight)
    temp = Temperature(1.0)
    logp = torch.tensor([-1.0, -3.0])
    # -(log alpha (log pi + H)).mean(): the gradient in log alpha is -(mean log pi + H)
    temp.loss(logp, target_entropy=-4.0).backward()
    assert math.isclose(temp.log_alpha.grad.item(), -(-2.0 - 4.0))
    q = QEnsemble(3, 2, n=3, dims=(4,))
    assert q(torch.zeros(5, 3), torch.zeros(5, 2)).shape == (3, 5)


def test_dsrl_base_sampler_is_dppos_leading_ddim_grid():
    p = DiffusionPolicy(DiffusionConfig(denoising_steps=20), 3, 2, 4, 4)
    assert p.timesteps(SamplerConfig("ode", 5, spacing="leading")).tolist() == [16, 12, 8, 4, 0, -1]
    assert p.timesteps(SamplerConfig("ode", 8, spacing="leading")).tolist() == [14, 12, 10, 8, 6, 4, 2, 0, -1]


@pytest.mark.parametrize("method", ["dsrl", "sac"])
def test_updates_start_after_warmup_and_run_utd_per_transition(method):
    m, ctx = build_method(TrialSpec("toy", "reach", method, 0, "smoke"))
    cfg, per_iter = m.cfg, m.cfg.n_envs * m.cfg.n_steps
    expected = owed = 0.0
    while ctx.counters.env_steps < ctx.budget.env_steps:
        held = m.replay.added
        m.train_iteration()
        added = m.replay.added - held
        assert 0 < added <= per_iter  # fewer only where the budget's end cuts the collection short
        if m.replay.added >= cfg.learning_starts:
            owed += cfg.utd * added
            expected += math.floor(owed)
            owed -= math.floor(owed)
        assert ctx.counters.grad_steps == expected == m.updates
    assert expected > 0, "the test should reach past the warm-up"
    ctx.env.close()


def test_truncations_bootstrap_and_terminals_do_not():
    """The toy reach ends an episode on touching the obstacle (terminated) or at 24 chunk steps
    (truncated): only the first is stored as a terminal."""
    m, ctx = build_method(TrialSpec("toy", "reach", "dsrl", 0, "smoke"))
    seen = []
    orig = ctx.collectors[0].collect

    def spy(fn, n):
        b = orig(fn, n)
        seen.append(b)
        return b

    ctx.collectors[0].collect = spy
    for _ in range(40):
        m.train_iteration()
    term = torch.cat([b.terminated.flatten() for b in seen])
    trunc = torch.cat([b.truncated.flatten() for b in seen])
    assert trunc.any() and term.any(), "the rollout should hold both kinds of episode end"
    stored = m.replay.state_dict()["terminated"]
    assert torch.equal(stored.bool(), term[-len(stored):])
    ctx.env.close()


def test_dsrl_trains_the_noise_policy_and_leaves_the_base_policy_unchanged():
    m, ctx = build_method(TrialSpec("toy", "reach", "dsrl", 0, "smoke"))
    base = copy.deepcopy(ctx.policy.state_dict())
    actor = copy.deepcopy(m.actor.state_dict())
    for _ in range(30):
        m.train_iteration()
    assert m.updates > 0
    assert all(torch.equal(v, ctx.policy.state_dict()[k]) for k, v in base.items())
    assert any(not torch.equal(v, m.actor.state_dict()[k]) for k, v in actor.items())
    # evaluation: DDIM (eta 0, leading grid) from the noise bound * tanh(mu(s)), no other randomness
    obs = torch.randn(5, ctx.policy_spec.obs_dim)
    noise = m.cfg.noise_bound * torch.tanh(m.actor(obs)[0]).view(5, *ctx.policy.shape)
    want = ctx.policy.sample(obs, SamplerConfig("ode", m.cfg.ddim_steps, spacing="leading"), train=False,
                             init_noise=noise).actions
    for seed in (0, 1):
        got = act_with(ctx.policy, m.eval_parts(), obs, torch.Generator().manual_seed(seed))
        assert torch.equal(got, want)
    ctx.env.close()


@pytest.mark.parametrize("setting", ["dsrl.noise_bound=0", "dsrl.utd=0", "sac.utd=1000", "dsrl.combine=max",
                                     "rsm.warmup=random"])
def test_an_out_of_range_or_unknown_setting_is_one_line_and_exit_2(setting, tmp_path, capfd):
    rc = main(["run", "--suite", "toy", "--tasks", "bandit", "--methods", setting.split(".")[0], "--budget", "smoke",
               "--set", setting, "--results", str(tmp_path / "r"), "--scheduler", "serial"])
    err = capfd.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and setting.split(".")[1].split("=")[0] in err[0], err
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_rsm_loss_with_the_true_q_moves_the_toy_policy_toward_the_better_mode():
    """RSM's policy step alone, its critics replaced by the toy bandit's true Q (0.2 r, the reward scale):
    at the reference's 64 candidates and a temperature sharp for this Q's scale, the shared checkpoint's
    success rises (0.23 -> about 0.5 in 200 steps, seed 0). Checks the loss, apart from critic learning."""
    import numpy as np

    from bench.offpolicy import descend
    from suites.toy import bandit_reward

    m, ctx = build_method(TrialSpec("toy", "bandit", "rsm", 0, "quick",
                                    (("rsm.candidates", "64"), ("rsm.weight_scale", "50"))))
    norm = ctx.normalizer

    def raw_obs(obs):
        return ((obs + 1) / 2 * (norm.obs_high - norm.obs_low) + norm.obs_low).double().numpy()

    def reward(obs, chunk):  # the first executed action
        return bandit_reward(raw_obs(obs), np.clip(norm.unact(chunk[:, 0]).double().numpy(), -1, 1))

    class TrueQ(torch.nn.Module):
        def forward(self, obs, act):
            q = torch.as_tensor(0.2 * reward(obs, act.view(len(act), -1, norm.act_low.numel())), dtype=torch.float32)
            return torch.stack([q, q])

    m.critic = TrueQ()
    rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)

    def states(n):
        return norm.obs(torch.as_tensor(rng.uniform(-1, 1, size=(n, 2)), dtype=torch.float32))

    @torch.no_grad()
    def success():
        obs = states(512)
        chunk = m.actor.sample(obs, m.sampler, train=False, generator=gen, record_logprob=False).actions
        return float((reward(obs, chunk) > 0.6).mean())

    before, alpha = success(), m.temperature.alpha.detach()
    for _ in range(200):
        obs = states(256)
        with torch.no_grad():
            chunk = m.best_of(obs, None)
        descend(m.reweighted_loss(obs, chunk, alpha), m.actor_opt)
    after = success()
    assert after > before + 0.15, (before, after)
    ctx.env.close()
