"""FPO (McAllister et al. 2025): PPO for a flow policy, with the likelihood ratio replaced by the
exponentiated difference of conditional-flow-matching losses.

For every executed chunk a (sampled by the policy's ODE from x_0 ~ N(0, I)), N_mc draws (t_j, eps_j)
are stored at rollout with their losses under the rollout parameters, and the update uses the same
draws in every epoch. As the FPO playground's defaults, t_j is drawn uniformly from the sampler's grid
{t_i} = {i/K} (`t_sampler="grid"`; "uniform": t ~ U[0, 1)) and the loss scores the noise the velocity
implies (`cfm_target="eps"`, the playground's "u_but_supervise_as_eps"):
    l_j(theta) = mean over executed chunk elements of t_j^2 ||v_theta(t_j a + (1 - t_j) eps_j, t_j, s) - (a - eps_j)||^2
(`cfm_target="velocity"` drops the t_j^2 weight: the plain velocity error). Ratios:
    ratio_mode "averaged" (FPO):   r = exp(mean_j l_j(theta_old) - mean_j l_j(theta)), one ratio per env step;
    ratio_mode "per_sample" (FPO++): r_j = exp(clip(l_j(theta_old) - l_j(theta), +-per_sample_log_ratio_clip)),
                                     every draw its own clipped term (the playground's clip is 3).
PPO's clip, a critic with GAE, no entropy term; evaluation runs the same ODE, noise free.
FPO++'s safeguards are options (off by default, vanilla FPO has none): `loss_clamp` (hard clamp of both
losses, 20 in FPO++ locomotion), `log_ratio_cap` (the log-ratio capped from above with a straight-through
gradient, 10 there) and `trust_region="aspo"` (PPO's clip where A > 0, SPO's
r A - |A| / (2 clip) (r - 1)^2 where A <= 0).
Readings and deviations: docs/reference/methods.md, "FPO".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from bench import Critic, OnPolicyMethod, RunningReturnStd, clipped_policy_loss, normalize, register_method


@dataclass(frozen=True)
class FPOConfig:
    # No FPO reference config exists for these suites; rollout and critic follow the harness's on-policy
    # methods, the estimator and clip follow the FPO paper's code (docs/reference/methods.md, "FPO").
    n_envs: int = 40
    n_steps: int = 500
    update_epochs: int = 10
    batch_size: int = 50_000
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.05  # FPO's playground
    n_mc: int = 8  # (t, eps) draws per action
    cfm_target: Literal["eps", "velocity"] = "eps"  # playground: output_mode="u_but_supervise_as_eps"
    t_sampler: Literal["grid", "uniform"] = "grid"  # playground: discretize_t_for_training=True
    per_sample_log_ratio_clip: float | None = 3.0  # per_sample mode only (the playground's +-3)
    ratio_mode: Literal["averaged", "per_sample"] = "averaged"
    cfm_scope: Literal["executed", "chunk"] = "executed"  # which chunk steps the CFM loss covers
    action_perturb_std: float = 0.0  # Gaussian noise on the executed chunk (FPO++ locomotion: 0.02)
    trust_region: Literal["ppo", "aspo"] = "ppo"  # aspo: FPO++ locomotion's default
    loss_clamp: float | None = None  # FPO++ locomotion: 20
    log_ratio_cap: float | None = None  # FPO++ locomotion: 10 (straight-through)
    vf_coef: float = 0.5
    max_grad_norm: float | None = 1.0  # over the actor's parameters
    reward_scaling: bool = True
    critic_warmup_iters: int = 0
    critic_dims: tuple[int, ...] = (256, 256, 256)
    critic_residual: bool = False  # the FPO playground's critic is a plain MLP


def fpo_ratio(loss_new: torch.Tensor, loss_old: torch.Tensor, mode: str, per_sample_clip: float | None = None
              ) -> torch.Tensor:
    """CFM losses (B, N) under the new and the rollout parameters -> log-ratios: (B,) averaged over the
    draws before the difference, or (B, N) per draw, clamped to +-per_sample_clip (no gradient beyond)."""
    if mode == "averaged":
        return loss_old.mean(1) - loss_new.mean(1)
    log_ratio = loss_old - loss_new
    return log_ratio if per_sample_clip is None else log_ratio.clamp(-per_sample_clip, per_sample_clip)


def draw_times(B: int, n: int, grid: torch.Tensor | None, generator: torch.Generator) -> torch.Tensor:
    """(B, n) CFM times: uniform draws from the sampler's grid (K,) of Euler-step times, or t ~ U[0, 1)
    when grid is None."""
    if grid is None:
        return torch.rand(B, n, generator=generator)
    return grid[torch.randint(0, len(grid), (B, n), generator=generator)]


def clamp_ste(x: torch.Tensor, upper: float) -> torch.Tensor:
    """min(x, upper) in the forward pass, the identity in the backward pass (straight-through)."""
    return x - (x - x.clamp(max=upper)).detach()


def aspo_objective(ratio: torch.Tensor, adv: torch.Tensor, clip: float) -> torch.Tensor:
    """Elementwise FPO++ ASPO objective (to maximize): PPO's clipped surrogate where A > 0, SPO's
    r A - |A| (r - 1)^2 / (2 clip) where A <= 0."""
    ppo = torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv)
    spo = ratio * adv - adv.abs() / (2 * clip) * (ratio - 1) ** 2
    return torch.where(adv > 0, ppo, spo)


@register_method("fpo")
class FPO(OnPolicyMethod):
    Config = FPOConfig
    policy_family = "flow"
    eval_sampler = "flow-ode"
    transient = (*OnPolicyMethod.transient, "actor_params")
    later_defaults = {"trust_region": "ppo", "loss_clamp": None, "log_ratio_cap": None}  # the FPO++ options
    presets = {"manipulation": {"gamma": 0.999, "n_envs": 50, "critic_warmup_iters": 1}}

    def __init__(self, cfg: FPOConfig, ctx):
        super().__init__(cfg, ctx)
        self.actor = ctx.policy
        self.critic = Critic(ctx.policy_spec.obs_dim, cfg.critic_dims, residual=cfg.critic_residual)
        self.actor_params = list(self.actor.net.parameters())
        self.actor_opt = torch.optim.Adam(self.actor_params, lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.start_rollouts()
        self.scaler = RunningReturnStd(cfg.n_envs) if cfg.reward_scaling else None

    def cfm(self, obs, actions, t, eps) -> torch.Tensor:
        return self.actor.cfm_losses(obs, actions, t, eps, executed_only=self.cfg.cfm_scope == "executed",
                                     target=self.cfg.cfm_target)

    @torch.no_grad()
    def rollout_step(self, obs):
        cfg, gen = self.cfg, self.ctx.generator
        actions, _ = self.actor.sample(obs, gen)
        if cfg.action_perturb_std > 0:  # the perturbed chunk is what runs and what the losses score
            actions = (actions + cfg.action_perturb_std * torch.randn(actions.shape, generator=gen)).clamp(-1, 1)
        B = obs.shape[0]
        t = draw_times(B, cfg.n_mc, self.actor.times() if cfg.t_sampler == "grid" else None, gen)
        eps = torch.randn(B, cfg.n_mc, *self.actor.shape, generator=gen)
        return actions, {"actions": actions, "t": t, "eps": eps, "cfm_old": self.cfm(obs, actions, t, eps)}

    def policy_loss(self, obs, ex, adv, i):
        cfg = self.cfg
        new = self.cfm(obs[i], ex["actions"][i], ex["t"][i], ex["eps"][i])
        old = ex["cfm_old"][i]
        if cfg.loss_clamp is not None:  # hard clamps: no gradient through a clamped loss
            new, old = new.clamp(max=cfg.loss_clamp), old.clamp(max=cfg.loss_clamp)
        log_ratio = fpo_ratio(new, old, cfg.ratio_mode, cfg.per_sample_log_ratio_clip)
        if cfg.log_ratio_cap is not None:
            log_ratio = clamp_ste(log_ratio, cfg.log_ratio_cap)
        a = normalize(adv[i])
        a = a if log_ratio.dim() == 1 else a[:, None].expand_as(log_ratio)
        pg, kl, clipfrac = clipped_policy_loss(log_ratio, torch.zeros_like(log_ratio), a, cfg.clip)
        if cfg.trust_region == "aspo":
            pg = -aspo_objective(log_ratio.exp(), a, cfg.clip).mean()
        return pg, {"pg_loss": pg.item(), "approx_kl": kl.item(), "clipfrac": clipfrac.item(),
                    "abs_log_ratio": log_ratio.abs().mean().item(), "cfm_loss": new.mean().item()}

    def optimizers(self, warmup):
        return [self.critic_opt] if warmup else [self.actor_opt, self.critic_opt]

    def clip_params(self):
        return self.actor_params
