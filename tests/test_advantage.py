"""Advantages against straightforward independent implementations: per-env, per-step Python loops."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from bench.advantage import RunningReturnStd, gae, group_advantages
from bench.rollout import StepBatch
from bench.updates import gae_targets

T, N, GAMMA, LAM = 37, 5, 0.97, 0.9


def _episode_data(seed: int):
    """Random rewards and values with many terminations and truncations (never both at once)."""
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=(T, N))
    values = rng.normal(size=(T, N))
    v_final = rng.normal(size=(T, N))  # V(final_obs): only read at truncated steps
    v_last = rng.normal(size=N)  # V(next_obs) after the batch
    u = rng.random((T, N))
    terminated, truncated = u < 0.12, (u >= 0.12) & (u < 0.22)
    return rewards, values, v_final, v_last, terminated, truncated


def _reference_gae(rewards, values, v_final, v_last, terminated, truncated, gamma, lam):
    """One env at a time, backwards through time, written out case by case."""
    adv = np.zeros_like(rewards)
    for n in range(rewards.shape[1]):
        running = 0.0
        for t in reversed(range(rewards.shape[0])):
            if terminated[t, n]:  # no bootstrap, the recursion stops here
                running = rewards[t, n] - values[t, n]
            elif truncated[t, n]:  # bootstrap from the truncated episode's own final observation
                running = rewards[t, n] + gamma * v_final[t, n] - values[t, n]
            else:
                nxt = values[t + 1, n] if t + 1 < rewards.shape[0] else v_last[n]
                running = rewards[t, n] + gamma * nxt - values[t, n] + gamma * lam * running
            adv[t, n] = running
    return adv, adv + values


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gae_matches_reference(seed):
    r, v, vf, vl, term, trunc = _episode_data(seed)
    assert term.any() and trunc.any()
    ended = term | trunc
    next_v = np.where(ended, vf, np.concatenate([v[1:], vl[None]], 0))
    t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    adv, ret = gae(t(r), t(v), t(next_v), torch.as_tensor(term), torch.as_tensor(ended), GAMMA, LAM)
    ref_adv, ref_ret = _reference_gae(r, v, vf, vl, term, trunc, GAMMA, LAM)
    np.testing.assert_allclose(adv.numpy(), ref_adv, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ret.numpy(), ref_ret, rtol=1e-12, atol=1e-12)


def test_gae_lambda_one_is_discounted_return_minus_value():
    """lam = 1, no episode ends: advantage = sum_k gamma^k r_{t+k} + gamma^(T-t) V_last - V_t."""
    rng = np.random.default_rng(5)
    r, v, vl = rng.normal(size=(T, 1)), rng.normal(size=(T, 1)), rng.normal(size=1)
    none = torch.zeros(T, 1, dtype=torch.bool)
    next_v = np.concatenate([v[1:], vl[None]], 0)
    adv, _ = gae(torch.as_tensor(r), torch.as_tensor(v), torch.as_tensor(next_v), none, none, GAMMA, 1.0)
    expect = [sum(GAMMA**k * r[t + k, 0] for k in range(T - t)) + GAMMA ** (T - t) * vl[0] - v[t, 0] for t in range(T)]
    np.testing.assert_allclose(adv[:, 0].numpy(), expect, rtol=1e-10)


class _LinearCritic(torch.nn.Module):
    def __init__(self, obs_dim):
        super().__init__()
        self.w = torch.nn.Parameter(torch.linspace(-1, 1, obs_dim))

    def forward(self, obs):
        return obs @ self.w + 0.3


@pytest.mark.parametrize("scaled", [False, True])
def test_gae_targets_bootstrap_truncation_from_final_obs(scaled):
    """bench.updates.gae_targets on a StepBatch: truncated steps bootstrap from V(final_obs), the last step
    from V(next_obs), terminated steps from nothing; optional reward scaling applied first."""
    d = 3
    r, _, _, _, term, trunc = _episode_data(7)
    g = torch.Generator().manual_seed(0)
    obs, final_obs, next_obs = torch.randn(T, N, d, generator=g), torch.randn(T, N, d, generator=g), torch.randn(N, d)
    batch = StepBatch(obs, torch.as_tensor(r, dtype=torch.float32), torch.as_tensor(term), torch.as_tensor(trunc),
                      final_obs, next_obs, {})
    critic = _LinearCritic(d)
    scaler = RunningReturnStd(N, GAMMA) if scaled else None
    ref_scaler = copy.deepcopy(scaler)
    adv, ret, values = gae_targets(batch, critic, GAMMA, LAM, scaler)

    with torch.no_grad():
        v = critic(obs).double().numpy()
        vf = critic(final_obs).double().numpy()
        vl = critic(next_obs).double().numpy()
    rew = batch.rewards.double().numpy()
    if scaled:
        rew = ref_scaler(batch.rewards.numpy(), (term | trunc)).astype(np.float64)
    ref_adv, ref_ret = _reference_gae(rew, v, vf, vl, term, trunc, GAMMA, LAM)
    np.testing.assert_allclose(values.numpy(), v, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(adv.numpy(), ref_adv, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(ret.numpy(), ref_ret, rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------------------------------------
# group-relative advantages


def _scores(seed=0, n_groups=6, G=8):
    s = np.random.default_rng(seed).normal(size=(n_groups, G))
    s[2] = 0.75  # a zero-variance group
    return s


def test_group_std_mode():
    s = _scores()
    adv, degenerate = group_advantages(s, "std", clip=1e9)
    for i, row in enumerate(s):
        if i == 2:
            assert degenerate[i] and np.all(adv[i] == 0)
            continue
        mean, std = sum(row) / len(row), np.sqrt(sum((x - sum(row) / len(row)) ** 2 for x in row) / len(row))
        np.testing.assert_allclose(adv[i], (row - mean) / (std + 1e-8), rtol=1e-10)
    assert degenerate.tolist() == [i == 2 for i in range(len(s))]


def test_group_none_and_global_std_modes():
    s = _scores(1)
    centred = s - s.mean(1, keepdims=True)
    adv, _ = group_advantages(s, "none", clip=1e9)
    np.testing.assert_allclose(adv, centred, atol=1e-12)
    adv, _ = group_advantages(s, "global_std", clip=1e9)
    np.testing.assert_allclose(adv, centred / (np.std(s) + 1e-8), atol=1e-12)
    assert np.all(adv[2] == 0)


def test_group_quasi_norm():
    s = _scores(2)
    G = s.shape[1]
    p2, _ = group_advantages(s, "quasi_norm", p=2.0, clip=1e9)
    std, _ = group_advantages(s, "std", clip=1e9)
    np.testing.assert_allclose(p2, std, rtol=1e-6, atol=1e-6)  # p = 2 is population-std normalization
    p, _ = group_advantages(s, "quasi_norm", p=0.8, clip=1e9)
    for i, row in enumerate(s):
        if i == 2:
            assert np.all(p[i] == 0)
            continue
        c = row - row.mean()
        np.testing.assert_allclose(p[i], np.sqrt(G) * c / sum(abs(x) ** 0.8 for x in c) ** (1 / 0.8), rtol=1e-8)


def test_group_clip_and_bad_mode():
    s = np.array([[0.0] * 15 + [1.0]])  # one outlier: its std-normalized advantage is sqrt(15)
    adv, _ = group_advantages(s, "std", clip=2.0)
    assert adv.max() == 2.0 and np.isclose(adv.min(), -1 / np.sqrt(15), rtol=1e-6)
    with pytest.raises(ValueError, match="accepted"):
        group_advantages(s, "bogus")


# ---------------------------------------------------------------------------------------------
# reward scaling


def test_running_return_std_follows_the_reference_scaler():
    """DPPO's RunningRewardScaler: running return with gamma 0.99 (the default, whatever the task's
    gamma), Chan's parallel moments with M2 / (count - 1), scaled rewards clipped to +-10."""
    rng = np.random.default_rng(3)
    n = 4
    scaler = RunningReturnStd(n)
    assert scaler.gamma == 0.99 and scaler.clip == 10.0
    ret, count, mean, var = np.zeros(n), 1e-4, 0.0, 1.0
    for _ in range(3):  # state carries over between calls
        rewards = rng.normal(1.0, 2.0, size=(11, n))
        ended = rng.random((11, n)) < 0.2
        out = scaler(rewards, ended)
        rets = []
        for t in range(11):
            ret = ret * 0.99 + rewards[t]
            rets.append(ret.copy())
            ret = np.where(ended[t], 0.0, ret)
        x = np.array(rets).ravel()
        tot = count + x.size
        delta = x.mean() - mean
        m2 = var * count + x.var() * x.size + delta**2 * count * x.size / tot
        mean, var, count = mean + delta * x.size / tot, m2 / (tot - 1), tot
        np.testing.assert_allclose(scaler.var, var, rtol=1e-12)
        np.testing.assert_allclose(out, np.clip(rewards / np.sqrt(var + 1e-8), -10, 10), rtol=1e-12)
    scaler.count, scaler.var = 1e9, 1e-2  # a settled small return std: a reward of 5 scales to ~50
    out = scaler(np.array([[5.0, -5.0, 0.5, 0.0]]), np.zeros((1, n), bool))
    np.testing.assert_allclose(out[0, :2], [10.0, -10.0])
    assert abs(out[0, 2]) < 10
