"""PPO pieces shared by Gaussian PPO, DPPO and NCDPO: GAE targets over a StepBatch, clipped losses."""

from __future__ import annotations

import torch

from bench.advantage import RunningReturnStd, gae
from bench.rollout import StepBatch
from bench.timing import phase


@torch.no_grad()
def gae_targets(batch: StepBatch, critic: torch.nn.Module, gamma: float, lam: float,
                scaler: RunningReturnStd | None = None):
    """-> (advantages (T, N), returns (T, N), values (T, N)). Truncated steps bootstrap from
    V(final_obs); the step after the batch bootstraps from V(next_obs)."""
    with phase("value"):
        return _gae_targets(batch, critic, gamma, lam, scaler)


def _gae_targets(batch, critic, gamma, lam, scaler):
    T, N = batch.rewards.shape
    rewards = batch.rewards
    ended = batch.terminated | batch.truncated
    if scaler is not None:
        rewards = torch.as_tensor(scaler(rewards.numpy(), ended.numpy()), dtype=torch.float32)
    values = critic(batch.obs.flatten(0, 1)).view(T, N)
    v_final = critic(batch.final_obs.flatten(0, 1)).view(T, N)
    v_next = torch.cat([values[1:], critic(batch.next_obs)[None]], 0)
    next_values = torch.where(ended, v_final, v_next)
    adv, ret = gae(rewards, values, next_values, batch.terminated, ended, gamma, lam)
    return adv, ret, values


def clipped_policy_loss(new_logp, old_logp, adv, clip):
    """PPO clip. `clip` a float or a tensor broadcast with adv. -> (loss, approx_kl, clipfrac)."""
    log_ratio = new_logp - old_logp
    ratio = log_ratio.exp()
    loss = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1 - clip, 1 + clip)).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean()
        clipfrac = ((ratio - 1).abs() > clip).float().mean()
    return loss, approx_kl, clipfrac


def normalize(x: torch.Tensor) -> torch.Tensor:
    return (x - x.mean()) / (x.std() + 1e-8) if x.numel() > 1 else x


def optimizer_step(loss, optimizers, counters, clip_params=None, max_grad_norm: float | None = None) -> None:
    """zero_grad -> backward -> optional grad-norm clip of clip_params -> step each optimizer in
    order; counts one gradient step."""
    for opt in optimizers:
        opt.zero_grad()
    loss.backward()
    if max_grad_norm is not None and clip_params is not None:
        torch.nn.utils.clip_grad_norm_(clip_params, max_grad_norm)
    for opt in optimizers:
        opt.step()
    counters.grad_steps += 1


def minibatches(n: int, size: int, epochs: int, generator: torch.Generator, drop_last: bool = False):
    """Yield index tensors of `size` over `epochs` random permutations of range(n). The last one of an
    epoch may be smaller; with drop_last it is skipped (max(1, n // size) minibatches an epoch, as DPPO's
    agents: with n < size the one minibatch is all of n). Breaking out of the loop stops all epochs."""
    for _ in range(epochs):
        perm = torch.randperm(n, generator=generator)
        starts = range(0, max(1, n // size) * size, size) if drop_last else range(0, n, size)
        for start in starts:
            yield perm[start:start + size]


def chain_step_loss(policy, sc, obs, x, x_next, j, old_logp, adv, clip, timesteps=None,
                    ref_net=None, kl_coef: float = 0.0, kl_to: str = "reference"):
    """PPO clip on B stored denoising transitions x -> x_next at sampler steps j (B,), plus kl_coef x a KL
    penalty: kl_to="reference": closed-form KL to a reference denoiser with the same std,
    mean((mu - mu_ref)^2 / (2 std^2)) (Flow-GRPO); kl_to="old": 0.5 mean((logp - logp_old)^2) to the
    rollout policy (MixGRPO's script). -> (loss, {"pg_loss", "approx_kl", "clipfrac", "kl_ref"})."""
    new_logp, mean, std = policy.step_logprob(obs, x, x_next, j, sc, timesteps=timesteps)
    pg, kl, clipfrac = clipped_policy_loss(new_logp, old_logp, adv, clip)
    loss, kl_ref = pg, torch.zeros(())
    if kl_coef > 0 and kl_to == "old":
        kl_ref = 0.5 * ((new_logp - old_logp) ** 2).mean()
        loss = loss + kl_coef * kl_ref
    elif kl_coef > 0:
        ts = policy.timesteps(sc) if timesteps is None else timesteps
        with torch.no_grad():
            ref_mean, _ = policy.step_dist(x, ts[j], ts[j + 1], obs, sc, True, ref_net)
        kl_ref = ((mean - ref_mean) ** 2 / (2 * std**2)).mean()
        loss = loss + kl_coef * kl_ref
    return loss, {"pg_loss": pg.item(), "approx_kl": kl.item(), "clipfrac": clipfrac.item(), "kl_ref": kl_ref.item()}


def mean_stats(stats: list[dict[str, float]]) -> dict[str, float]:
    return {k: sum(s[k] for s in stats) / len(stats) for k in stats[0]} if stats else {}


def pair_value_loss(critic, obs: torch.Tensor, returns: torch.Tensor, e: torch.Tensor, dedupe: bool = True):
    """0.5 * mean over minibatch pairs of (V(obs[e]) - returns[e])^2, e (B,) env-step indices with
    repeats (one per sampled denoising step). With `dedupe` the critic runs once per distinct env
    step and each squared error is weighted by its multiplicity: the same loss and gradient, fewer
    critic passes."""
    if not dedupe:
        return 0.5 * ((critic(obs[e]) - returns[e]) ** 2).mean()
    uniq, counts = torch.unique(e, return_counts=True)
    return 0.5 * (counts * (critic(obs[uniq]) - returns[uniq]) ** 2).sum() / len(e)
