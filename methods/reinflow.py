"""ReinFlow (Zhang et al. 2025): PPO over a flow policy whose Euler steps carry learned Gaussian noise.

A noise network sigma(s, t_i), bounded to [min_std, max_std], turns the K-step Euler ODE into a Markov
chain x_0 ~ N(0, I), x_{i+1} ~ N(mu_i, sigma_i^2) with mu_i = clamp(x_i + v(x_i, t_i, s)/K, -1, 1), so
the chain's log-density is exact:
    L = [log N(x_0; 0, I) + sum_i log N(x_{i+1}; mu_i, sigma_i^2)] / ((K + 1) Ta Da),  clamped to [-1, 1]
(the reference sums over the chunk's elements and divides by the steps and elements). One ratio per env
step, exp(L_new - L_old), enters PPO's clip; the entropy of every transition (and of x_0), normalized
the same way, is a bonus. Evaluation runs the noise-free ODE.
Rollouts store x_0 .. x_K with the last latent clamped to [-1, 1], as the reference: that clamped value
is executed and scored. Readings and deviations: docs/reference/methods.md, "ReinFlow".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from bench import (
    LOG_2PI,
    Critic,
    OnPolicyMethod,
    RunningReturnStd,
    clipped_policy_loss,
    minibatches,
    mlp,
    normal_logprob,
    normalize,
    register_method,
    run_on_device,
)


@dataclass(frozen=True)
class ReinFlowConfig:
    n_envs: int = 40  # ReinFlow gym (hopper-v2) fine-tuning defaults
    n_steps: int = 500  # chunk steps per env per iteration
    update_epochs: int = 5
    batch_size: int = 50_000
    repeat_samples: int = 10  # minibatches are drawn from the rollout's indices repeated this often
    actor_lr: float = 4.5e-5  # AdamW, weight decay 0: velocity and noise networks
    critic_lr: float = 6.5e-4
    critic_weight_decay: float = 1e-5
    gamma: float = 0.99  # per chunk step; also the running-return discount of the reward scaling
    gae_lambda: float = 0.95
    clip: float = 0.01
    vf_coef: float = 0.5
    ent_coef: float = 0.03
    target_kl: float | None = 1.0
    max_grad_norm: float | None = None
    reward_scaling: bool = True
    critic_warmup_iters: int = 0
    min_std: float = 0.10  # noise bounds; min_std is also the sampling floor
    max_std: float = 0.24
    noise_schedule: Literal["learn_decay", "learn"] = "learn_decay"
    max_noise_hold_ratio: float = 0.35  # learn_decay: max_std held for this fraction of the iterations,
    max_noise_decay_ratio: float = 0.7  # then cosine-annealed to min_std + 0.7 (max_std - min_std)
    noise_dims: tuple[int, ...] = (64, 64)
    noise_activation: str = "tanh"
    logprob_clip: tuple[float, float] = (-1.0, 1.0)  # of the normalized chain log-prob
    noise_clip: float = 3.0  # step noise truncated at 3 std (the log-prob is the untruncated Gaussian's)
    critic_dims: tuple[int, ...] = (256, 256, 256)
    critic_residual: bool = True  # ReinFlow's CriticObs(residual_style=True): its ResidualMLP


class NoiseNet(nn.Module):
    """sigma(s, t_i): [time embedding of t_i (detached), obs] -> per-element std in [min_std, max_std]
    (tanh, then affine onto [log min^2, log max^2]). Bounds are settable (the learn_decay schedule)."""

    def __init__(self, in_dim: int, shape: tuple[int, int], dims: tuple[int, ...], activation: str,
                 min_std: float, max_std: float):
        super().__init__()
        self.shape = shape
        self.net = mlp(in_dim, dims, shape[0] * shape[1], activation)
        self.set_range(min_std, max_std)

    def set_range(self, min_std: float, max_std: float) -> None:
        if not 0 < min_std <= max_std:
            raise ValueError(f"noise bounds need 0 < min_std <= max_std, got {min_std}, {max_std}")
        self.logvar_min, self.logvar_max = 2 * math.log(min_std), 2 * math.log(max_std)

    def forward(self, time_emb: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """time_emb (B, E), obs (B, obs_dim) -> std (B, Ta, Da)."""
        raw = torch.tanh(run_on_device(self.net, torch.cat([time_emb, obs], -1)))
        logvar = self.logvar_min + (self.logvar_max - self.logvar_min) * (raw + 1) / 2
        return torch.exp(0.5 * logvar).view(-1, *self.shape)


def decayed_max_std(iteration: int, total: int, min_std: float, max_std: float, hold: float, decay: float) -> float:
    """learn_decay: max_std for the first hold * total iterations, then cosine-annealed to
    min_std + decay (max_std - min_std) at iteration total."""
    end = min_std + decay * (max_std - min_std)
    start_it = hold * total
    if iteration <= start_it:
        return max_std
    p = min(1.0, (iteration - start_it) / max(total - start_it, 1e-9))
    return end + (max_std - end) * 0.5 * (1 + math.cos(math.pi * p))


@register_method("reinflow")
class ReinFlow(OnPolicyMethod):
    Config = ReinFlowConfig
    policy_family = "flow"
    eval_sampler = "flow-ode"
    transient = (*OnPolicyMethod.transient, "actor_params")
    presets = {
        # ReinFlow's robomimic state config (transport): task gamma 0.999, narrower noise from a (128, 128)
        # noise network, target KL 0.01, entropy 0.01, 50 envs, batch 10,000; its n_critic_warmup_itr 2
        # is one critic-only update (its iteration 0 only evaluates)
        "manipulation": {"n_envs": 50, "gamma": 0.999, "batch_size": 10_000, "ent_coef": 0.01, "target_kl": 0.01,
                         "min_std": 0.08, "max_std": 0.14, "noise_dims": (128, 128), "critic_warmup_iters": 1},
    }

    def __init__(self, cfg: ReinFlowConfig, ctx):
        super().__init__(cfg, ctx)
        self.actor = ctx.policy
        self.noise = NoiseNet(self.actor.cfg.flow_time_dim + ctx.policy_spec.obs_dim, self.actor.shape, cfg.noise_dims,
                              cfg.noise_activation, cfg.min_std, cfg.max_std)
        self.critic = Critic(ctx.policy_spec.obs_dim, cfg.critic_dims, residual=cfg.critic_residual)
        self.actor_params = [*self.actor.net.parameters(), *self.noise.parameters()]
        self.actor_opt = torch.optim.AdamW(self.actor_params, lr=cfg.actor_lr, weight_decay=0.0)
        self.critic_opt = torch.optim.AdamW(self.critic.parameters(), lr=cfg.critic_lr,
                                            weight_decay=cfg.critic_weight_decay)
        self.start_rollouts()
        self.scaler = RunningReturnStd(cfg.n_envs, gamma=cfg.gamma) if cfg.reward_scaling else None
        self.max_std = cfg.max_std  # the current upper noise bound (learn_decay moves it)
        self.noise.set_range(cfg.min_std, self.max_std)

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self.noise.set_range(self.cfg.min_std, self.max_std)

    def _step(self, x: torch.Tensor, i: int, obs: torch.Tensor):
        """Transition i of the noisy chain: -> (mean (B, Ta, Da), std (B, Ta, Da))."""
        mean = self.actor.euler_mean(x, i, obs)
        t = self.actor.times()[i].expand(x.shape[0])
        return mean, self.noise(self.actor.time_embedding(t).detach(), obs)

    def walk(self, obs: torch.Tensor, chain: torch.Tensor | None = None):
        """The noisy chain over obs (B, obs_dim): sampled (chain None; x_0 and the step noise from the
        trial's generator) or re-scored under current parameters (chain (B, K+1, Ta, Da)). One code path
        for both, so a rollout's log-prob is re-scored exactly at unchanged weights.
        -> (chain, normalized log-prob (B,) clamped, unclamped (B,), normalized entropy (B,), mean std)."""
        K, n, gen = self.actor.K, self.actor.act_steps, self.ctx.generator
        x = chain[:, 0] if chain is not None else torch.randn(obs.shape[0], *self.actor.shape, generator=gen)
        lp = normal_logprob(x, torch.zeros(()), torch.ones(()))[:, :n].sum(dim=(1, 2))
        ent = torch.full_like(lp, (0.5 + 0.5 * LOG_2PI) * n * self.actor.shape[1])
        xs, stds = [x], []
        for i in range(K):
            mean, std = self._step(xs[-1], i, obs)
            if chain is not None:
                x = chain[:, i + 1]
            else:
                z = torch.randn(x.shape, generator=gen).clamp(-self.cfg.noise_clip, self.cfg.noise_clip)
                x = mean + std * z
                x = x.clamp(-1, 1) if i == K - 1 else x  # the executed chunk; stored and scored clamped
            lp = lp + normal_logprob(x, mean, std)[:, :n].sum(dim=(1, 2))
            ent = ent + (0.5 + 0.5 * LOG_2PI + torch.log(std))[:, :n].sum(dim=(1, 2))
            xs.append(x)
            stds.append(std.mean())
        denom = (K + 1) * n * self.actor.shape[1]
        raw = lp / denom
        out_chain = chain if chain is not None else torch.stack(xs, 1)
        return out_chain, raw.clamp(*self.cfg.logprob_clip), raw, ent / denom, torch.stack(stds).mean()

    @torch.no_grad()
    def rollout_step(self, obs):
        chain, logp, *_ = self.walk(obs)
        return chain[:, -1], {"chain": chain, "logprob": logp}

    def minibatch_indices(self, n):
        """Minibatches of the rollout's indices repeated repeat_samples times (the reference's
        `repeat_samples`), each index taken modulo n."""
        for p in minibatches(n * self.cfg.repeat_samples, self.cfg.batch_size, self.cfg.update_epochs,
                             self.ctx.generator):
            yield p % n

    def policy_loss(self, obs, extras, adv, i):
        cfg = self.cfg
        _, new_logp, raw, ent, std = self.walk(obs[i], extras["chain"][i])
        pg, kl, clipfrac = clipped_policy_loss(new_logp, extras["logprob"][i], normalize(adv[i]), cfg.clip)
        clamped = ((raw < cfg.logprob_clip[0]) | (raw > cfg.logprob_clip[1])).float().mean()
        return pg - cfg.ent_coef * ent.mean(), {
            "pg_loss": pg.item(), "approx_kl": kl.item(), "clipfrac": clipfrac.item(), "entropy": ent.mean().item(),
            "noise_std": std.item(), "logprob_clamped": clamped.item()}

    def optimizers(self, warmup):
        return [self.critic_opt] if warmup else [self.actor_opt, self.critic_opt]

    def clip_params(self):
        return self.actor_params

    def end_iteration(self):
        """After the update, learn_decay moves the upper noise bound: the next rollout uses it. The
        schedule is indexed by the 0-based number of the iteration just finished, as the reference's."""
        cfg = self.cfg
        if cfg.noise_schedule == "learn_decay":
            self.max_std = decayed_max_std(self.iteration - 1, self.planned_iterations(), cfg.min_std, cfg.max_std,
                                           cfg.max_noise_hold_ratio, cfg.max_noise_decay_ratio)
            self.noise.set_range(cfg.min_std, self.max_std)
        return {"max_std": self.max_std}
