"""DPPO (Ren et al. 2024): PPO over the two-level MDP of env steps x denoising steps.

A frozen copy of the pretrained denoiser runs the first K - K' steps of every chain; the trained copy
runs the last K' and each of those steps is an action of the inner MDP. GAE runs over env (chunk)
steps; the advantage of an env step is shared by its K' denoising steps, discounted by
gamma_denoise^(K'-1-i). Minibatches sample (env step, denoising step) pairs jointly.
Deviation from the reference code: truncated episodes bootstrap from V(final observation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from bench import (
    Critic,
    EvalParts,
    OnPolicyMethod,
    RunningReturnStd,
    SamplerConfig,
    chain_step_loss,
    minibatches,
    normalize,
    pair_value_loss,
    register_method,
)


@dataclass(frozen=True)
class DPPOConfig:
    n_envs: int = 40  # DPPO gym fine-tuning defaults
    n_steps: int = 500  # chunk steps per env per iteration
    ft_denoising_steps: int = 10  # K': trained (last) denoising steps, of K = policy.denoising_steps
    update_epochs: int = 5
    batch_size: int = 50_000  # (env step, denoising step) pairs per minibatch
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    gamma: float = 0.99  # per chunk step
    gae_lambda: float = 0.95
    gamma_denoise: float = 0.99
    clip: float = 0.01  # clip at the cleanest trained step
    clip_base: float = 0.01  # clip at the noisiest trained step; exponential schedule in between
    clip_rate: float = 3.0
    vf_coef: float = 0.5
    target_kl: float | None = 1.0
    max_grad_norm: float | None = None
    reward_scaling: bool = True
    critic_warmup_iters: int = 0  # iterations that update only the critic
    min_sampling_std: float = 0.1
    min_logprob_std: float = 0.1
    critic_dims: tuple[int, ...] = (256, 256, 256)
    critic_residual: bool = True  # DPPO's CriticObs(residual_style=True): its ResidualMLP
    drop_partial_minibatch: bool = True  # DPPO's agents train total // batch_size minibatches ("skip last ones")


def clip_schedule(n_steps: int, base: float, final: float, rate: float = 3.0) -> torch.Tensor:
    """(K',) clip per trained step, i = 0 the noisiest: base + (final - base)(e^{rate i/(K'-1)} - 1)/(e^rate - 1).
    With K' = 1 the single step gets `final` (the reference divides by zero there)."""
    if n_steps == 1:
        return torch.tensor([final])
    i = torch.arange(n_steps, dtype=torch.float64)
    w = (torch.exp(rate * i / (n_steps - 1)) - 1) / (math.exp(rate) - 1)
    return (base + (final - base) * w).float()


def denoise_discount(n_steps: int, gamma_denoise: float) -> torch.Tensor:
    """(K',) weights gamma_denoise^(K'-1-i), i = 0 the noisiest trained step."""
    return gamma_denoise ** torch.arange(n_steps - 1, -1, -1, dtype=torch.float32)


@register_method("dppo")
class DPPO(OnPolicyMethod):
    Config = DPPOConfig
    policy_family = "diffusion"
    presets = {
        "manipulation": {"n_envs": 50, "gamma": 0.999, "batch_size": 7_500, "update_epochs": 10,
                         "clip_base": 0.001, "clip": 0.01, "critic_warmup_iters": 1},
        # critic_warmup_iters 1: the reference's n_critic_warmup_itr 2 counts its iteration 0, which only
        # evaluates (itr % val_freq == 0), so it makes one critic-only update
    }

    def __init__(self, cfg: DPPOConfig, ctx):
        super().__init__(cfg, ctx)
        self.actor = ctx.policy
        K, Kp = self.actor.K, cfg.ft_denoising_steps
        if not 1 <= Kp <= K:
            raise ValueError(f"ft_denoising_steps must be in [1, {K}], got {Kp}")
        self.n_frozen = K - Kp
        self.frozen = self.actor.frozen_copy()
        self.sampler = SamplerConfig("ddpm", min_sampling_std=cfg.min_sampling_std,
                                     min_logprob_std=cfg.min_logprob_std)
        self.critic = Critic(ctx.policy_spec.obs_dim, cfg.critic_dims, residual=cfg.critic_residual)
        self.actor_opt = torch.optim.Adam(self.actor.net.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.start_rollouts()
        self.scaler = RunningReturnStd(cfg.n_envs) if cfg.reward_scaling else None
        self.clips = clip_schedule(Kp, cfg.clip_base, cfg.clip, cfg.clip_rate)
        self.discount = denoise_discount(Kp, cfg.gamma_denoise)

    def eval_parts(self):
        """Evaluation runs the rollouts' DDPM chain (the frozen copy's early steps included) in eval mode: the
        natural std floored at 1e-3, not at min_sampling_std, and no noise at the last step (the reference's
        deterministic=True)."""
        return EvalParts(self.sampler, self.frozen, self.n_frozen)

    def rollout_step(self, obs):
        out = self.actor.sample(obs, self.sampler, train=True, generator=self.ctx.generator, frozen=self.frozen,
                                n_frozen=self.n_frozen)
        return out.actions, {"chain": out.chain[:, self.n_frozen:], "logprob": out.logprob[:, self.n_frozen:]}

    # minibatches sample (env step, trained denoising step) pairs p: env step p // K', step p % K' (0 = noisiest)
    def minibatch_indices(self, n):
        return minibatches(n * self.cfg.ft_denoising_steps, self.cfg.batch_size, self.cfg.update_epochs,
                           self.ctx.generator, self.cfg.drop_partial_minibatch)

    def value_loss(self, obs, ret, p):
        return pair_value_loss(self.critic, obs, ret, p // self.cfg.ft_denoising_steps)

    def policy_loss(self, obs, extras, adv, p):
        Kp = self.cfg.ft_denoising_steps
        e, i = p // Kp, p % Kp
        chain, old_logp = extras["chain"], extras["logprob"]  # (M, K'+1, Ta, Da), (M, K')
        a = normalize(adv[e]) * self.discount[i]
        pg, st = chain_step_loss(self.actor, self.sampler, obs[e], chain[e, i], chain[e, i + 1], i + self.n_frozen,
                                 old_logp[e, i], a, self.clips[i])
        st.pop("kl_ref")
        return pg, st

    def optimizers(self, warmup):
        return [self.critic_opt] if warmup else [self.actor_opt, self.critic_opt]
