"""NCDPO (Yang et al. 2025): the diffusion policy as a noise-conditioned deterministic policy, fine-tuned
by backpropagation through every denoising step.

Rollout: every noise of the chain (x_K and the per-step z_K..z_1, clamped to +-3) is pre-sampled and
stored; a^0 = f_theta(s, z) is the fine-tuning sampler (DDPM, std floored at min_sampling_std on every
step) run with those noises (`DiffusionPolicy.chain_from_noise`).
Our reading (there is no public code): a one-level PPO at the env (chunk) step with a GAE critic, as in
Gaussian PPO. The policy likelihood of an env step is that of the last Gaussian step,
    log pi_theta(a^0 | s, z) = log N(a^0; mu_theta(a^1_theta(s, x_K, z_K..z_2), t = 0, s), std_1^2),
with a^0 the stored (unclamped) final latent, a constant, and a^1 recomputed from the stored noises with
gradients through the whole chain; the log-prob is reduced like every per-step log-prob here (mean over
executed elements, each clamped to [-5, 2]). Ratio per env step, PPO clip, advantages normalized
per minibatch, rewards scaled by a running return std, truncations bootstrapped from V(final obs).
Memory: the backward pass keeps the activations of all K denoiser calls, so each minibatch is split
into micro-batches of `micro_batch` env steps whose gradients are accumulated (same update).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from bench import (
    NO_POLICY_STATS,
    Critic,
    OnPolicyMethod,
    RunningReturnStd,
    SamplerConfig,
    clipped_policy_loss,
    normalize,
    register_method,
)


@dataclass(frozen=True)
class NCDPOConfig:
    n_envs: int = 40  # DPPO gym fine-tuning rollout size
    n_steps: int = 500  # chunk steps per env per iteration
    update_epochs: int = 5
    batch_size: int = 50_000  # env steps per minibatch (one optimizer step)
    micro_batch: int = 1024  # env steps per backward pass; gradients accumulate over a minibatch
    sampler: Literal["ddpm", "ddim"] = "ddpm"
    sampler_steps: int | None = None  # None = K; ddim can skip steps (a shorter graph)
    eta: float = 1.0  # ddim only
    actor_lr: float = 1e-4  # DPPO gym (3e-4 learns the bandit faster but was unstable on reach)
    critic_lr: float = 1e-3
    gamma: float = 0.99  # per chunk step
    gae_lambda: float = 0.95
    clip: float = 0.1  # one ratio per env step carries the whole chain's change (DPPO: 0.01 per step)
    logprob_reduce: Literal["mean", "sum"] = "mean"
    ddim_eps: Literal["from_x0", "raw"] = "from_x0"  # DDIM direction term: noise implied by the clamped x0 (DPPO)
    vf_coef: float = 0.5
    target_kl: float | None = 1.0
    max_grad_norm: float | None = 1.0  # the graph through K steps can produce large gradients
    reward_scaling: bool = True
    critic_warmup_iters: int = 0  # iterations that update only the critic
    min_sampling_std: float = 0.1  # std floor of every step; the last step's std defines the likelihood
    min_logprob_std: float = 0.1
    critic_dims: tuple[int, ...] = (256, 256, 256)
    critic_residual: bool = True  # DPPO's CriticObs(residual_style=True): its ResidualMLP
    drop_partial_minibatch: bool = True  # DPPO's agents train total // batch_size minibatches ("skip last ones")


@register_method("ncdpo")
class NCDPO(OnPolicyMethod):
    Config = NCDPOConfig
    later_defaults = {"ddim_eps": "from_x0"}  # added later; its default ddpm sampler never reads it
    policy_family = "diffusion"
    presets = {
        "manipulation": {"n_envs": 50, "gamma": 0.999, "batch_size": 7_500, "update_epochs": 10,
                         "critic_warmup_iters": 1},
    }

    def __init__(self, cfg: NCDPOConfig, ctx):
        super().__init__(cfg, ctx)
        if cfg.micro_batch < 1:
            raise ValueError(f"micro_batch must be >= 1, got {cfg.micro_batch}")
        self.actor = ctx.policy
        self.sampler = SamplerConfig(cfg.sampler, cfg.sampler_steps, cfg.eta, cfg.min_sampling_std,
                                     cfg.min_logprob_std, logprob_reduce=cfg.logprob_reduce,
                                     ddim_eps=cfg.ddim_eps)
        self.ts = self.actor.timesteps(self.sampler)
        self.critic = Critic(ctx.policy_spec.obs_dim, cfg.critic_dims, residual=cfg.critic_residual)
        self.actor_opt = torch.optim.Adam(self.actor.net.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.start_rollouts()
        self.scaler = RunningReturnStd(cfg.n_envs) if cfg.reward_scaling else None

    # --- the noise-conditioned policy ------------------------------------------------------
    def forward_chain(self, obs, x_init, noise):
        """a^0 = f_theta(s, z) with the graph through every denoising step -> NoiseChain."""
        return self.actor.chain_from_noise(obs, x_init, noise, self.sampler, self.ts)

    def logprob(self, obs, x_init, noise, x0) -> torch.Tensor:
        """(B,) log N(x0; mu_theta(a^1(s, z)), std^2) of the stored final latents x0 (constants)."""
        out = self.forward_chain(obs, x_init, noise)
        return self.actor.gaussian_logprob(x0, out.last_mean, out.last_std, self.sampler)

    def rollout_step(self, obs):
        x_init, noise = self.actor.draw_noise(len(obs), self.sampler, self.ctx.generator, self.ts)
        out = self.forward_chain(obs, x_init, noise)
        logp = self.actor.gaussian_logprob(out.x0, out.last_mean, out.last_std, self.sampler)
        return out.actions, {"x_init": x_init, "noise": noise, "x0": out.x0, "logprob": logp}

    def policy_loss_backward(self, obs, x_init, noise, x0, old_logp, adv) -> dict[str, float]:
        """PPO-clip loss of one minibatch, backpropagated in micro-batches (gradients accumulate into
        .grad, weighted so that they equal the full-minibatch mean). -> stats."""
        n, stats = len(obs), {"pg_loss": 0.0, "approx_kl": 0.0, "clipfrac": 0.0}
        for s in range(0, n, self.cfg.micro_batch):
            sl = slice(s, s + self.cfg.micro_batch)
            new_logp = self.logprob(obs[sl], x_init[sl], noise[sl], x0[sl])
            pg, kl, clipfrac = clipped_policy_loss(new_logp, old_logp[sl], adv[sl], self.cfg.clip)
            w = len(new_logp) / n
            (pg * w).backward()
            for k, v in (("pg_loss", pg), ("approx_kl", kl), ("clipfrac", clipfrac)):
                stats[k] += w * v.item()
        return stats

    # --- the update of one minibatch (the loop around it is bench.onpolicy's) --------------------
    def optimizers(self, warmup):
        return [self.critic_opt] if warmup else [self.actor_opt, self.critic_opt]

    def update_minibatch(self, obs, ex, adv, ret, i, warmup):
        """Critic loss and the policy loss backpropagated in micro-batches (policy_loss_backward), then one
        step of each optimizer."""
        cfg = self.cfg
        self.actor_opt.zero_grad(), self.critic_opt.zero_grad()
        v_loss = self.value_loss(obs, ret, i)
        (cfg.vf_coef * v_loss).backward()
        st = dict(NO_POLICY_STATS)
        if not warmup:
            st = self.policy_loss_backward(obs[i], ex["x_init"][i], ex["noise"][i], ex["x0"][i], ex["logprob"][i],
                                           normalize(adv[i]))
            if cfg.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(self.actor.net.parameters(), cfg.max_grad_norm)
            self.actor_opt.step()
        self.critic_opt.step()
        self.ctx.counters.grad_steps += 1
        return {**st, "v_loss": v_loss.item()}
