"""Gaussian PPO: the DPPO paper's Gaussian baseline, fine-tuning a BC-pretrained MLP Gaussian policy
over action chunks (or training it from scratch with `--set init=scratch`).

The on-policy loop (rollout -> GAE, truncation bootstrapped -> minibatched PPO) is bench.onpolicy's;
this file holds the Gaussian sampler and its clipped loss.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from bench import Critic, OnPolicyMethod, RunningReturnStd, clipped_policy_loss, normalize, register_method


@dataclass(frozen=True)
class GaussianPPOConfig:
    init: Literal["pretrained", "scratch"] = "pretrained"  # scratch: no BC, a standard PPO (see presets)
    n_envs: int = 40  # DPPO gym fine-tuning
    n_steps: int = 500  # chunk steps per env per iteration
    update_epochs: int = 5
    batch_size: int = 50_000  # minibatch size (capped at the rollout size)
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    gamma: float = 0.99  # per chunk step
    gae_lambda: float = 0.95
    clip: float = 0.01  # matches the mean-over-elements log-prob
    logprob_reduce: Literal["mean", "sum"] = "mean"  # mean, clamped to [-5, 2] (DPPO); sum (standard PPO)
    noise_clip: float | None = 3.0  # sampling noise clamped to +-3 std (DPPO's randn_clip_value)
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    target_kl: float | None = 1.0
    max_grad_norm: float | None = None
    grad_clip_scope: Literal["actor", "all"] = "actor"  # which parameters max_grad_norm clips
    critic_warmup_iters: int = 0  # iterations that update only the critic
    std_init: float = 0.1  # fine-tuning std, state independent, learnable, clamped to [std_min, std_max]
    std_min: float = 0.01
    std_max: float = 0.2
    reward_scaling: bool = True  # divide rewards by a running std of the discounted return
    critic_dims: tuple[int, ...] = (256, 256, 256)
    critic_activation: str = "mish"
    critic_residual: bool = True  # DPPO's CriticObs(residual_style=True): its ResidualMLP
    drop_partial_minibatch: bool = True  # DPPO's agents train total // batch_size minibatches ("skip last ones")


@register_method("gaussian_ppo")
class GaussianPPO(OnPolicyMethod):
    Config = GaussianPPOConfig
    transient = (*OnPolicyMethod.transient, "actor_params", "clip_param_list")  # references to parameters
    eval_sampler = "gaussian-mean"
    policy_family = "gaussian"
    presets = {
        "manipulation": {"gamma": 0.999, "n_envs": 50, "batch_size": 7_500, "update_epochs": 10,
                         "critic_warmup_iters": 1},
        # a standard PPO (SB3 / CleanRL defaults): joint log-density, unsquashed mean, std 1, 64x64 tanh
        # networks (policy side: scratch_policy), lr 3e-4, clip 0.2, grad-norm clip 0.5 over all parameters
        "init:scratch": {"clip": 0.2, "logprob_reduce": "sum", "noise_clip": None, "std_init": 1.0,
                         "std_min": 1e-6, "std_max": 1e6, "actor_lr": 3e-4, "critic_lr": 3e-4,
                         "update_epochs": 10, "target_kl": None, "max_grad_norm": 0.5, "grad_clip_scope": "all",
                         "critic_dims": (64, 64), "critic_activation": "tanh", "critic_residual": False,
                         "drop_partial_minibatch": False},
    }
    scratch_policy = {"actor_dims": (64, 64), "actor_activation": "tanh", "squash": False}

    def __init__(self, cfg: GaussianPPOConfig, ctx):
        super().__init__(cfg, ctx)
        self.actor = ctx.policy
        self.actor.set_std_range(cfg.std_init, cfg.std_min, cfg.std_max)
        self.critic = Critic(ctx.policy_spec.obs_dim, cfg.critic_dims, cfg.critic_activation, cfg.critic_residual)
        # one Adam, two parameter groups: the same update as two optimizers, one call per step
        self.actor_params = list(self.actor.parameters())
        self.clip_param_list = self.actor_params + (list(self.critic.parameters()) if cfg.grad_clip_scope == "all"
                                                    else [])
        self.opt = torch.optim.Adam([{"params": self.actor_params, "lr": cfg.actor_lr},
                                     {"params": self.critic.parameters(), "lr": cfg.critic_lr}], foreach=True)
        self.start_rollouts()
        self.scaler = RunningReturnStd(cfg.n_envs) if cfg.reward_scaling else None

    def rollout_step(self, obs):
        actions, logp = self.actor.sample(obs, self.ctx.generator, noise_clip=self.cfg.noise_clip,
                                          reduce=self.cfg.logprob_reduce)
        return actions, {"actions": actions, "logprob": logp}

    def policy_loss(self, obs, extras, adv, i):
        cfg = self.cfg
        new_logp = self.actor.logprob(self.actor.mean(obs[i]), extras["actions"][i], reduce=cfg.logprob_reduce)
        pg, kl, clipfrac = clipped_policy_loss(new_logp, extras["logprob"][i], normalize(adv[i]), cfg.clip)
        loss = pg - cfg.ent_coef * self.actor.entropy() if cfg.ent_coef else pg
        return loss, {"pg_loss": pg.item(), "approx_kl": kl.item(), "clipfrac": clipfrac.item()}

    def optimizers(self, warmup):
        # warm-up: the actor's parameters get no gradient, so Adam skips them
        return [self.opt]

    def clip_params(self):
        return self.clip_param_list

    def end_iteration(self):
        return {"std": self.actor.std().mean().item()}
