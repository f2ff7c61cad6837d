"""Vanilla policy gradient (REINFORCE with a learned baseline and GAE) on the BC-pretrained Gaussian
policy: the smallest complete method, written only against `from bench import ...`.

The harness's on-policy template runs the loop (rollout -> GAE -> minibatches -> critic warm-up ->
optimizer steps); this file says how to act and what the policy loss is:
    loss = -mean(log pi(a | s) * A),  A normalized per minibatch,  one update epoch (on-policy).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from bench import Critic, OnPolicyMethod, RunningReturnStd, normalize, register_method


@dataclass(frozen=True)
class VPGConfig:
    n_envs: int = 16  # the budget's rollout size overrides these four (VPG.rollout_fields)
    n_steps: int = 64
    batch_size: int = 1024
    update_epochs: int = 1
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    gamma: float = 0.99
    gae_lambda: float = 0.95
    vf_coef: float = 0.5
    max_grad_norm: float | None = 1.0
    critic_warmup_iters: int = 0
    std: float = 0.1  # fixed exploration std of the Gaussian policy


@register_method("vpg")
class VPG(OnPolicyMethod):
    Config = VPGConfig
    policy_family = "gaussian"  # fine-tunes the shared BC Gaussian checkpoint
    eval_sampler = "gaussian-mean"

    def __init__(self, cfg: VPGConfig, ctx):
        super().__init__(cfg, ctx)
        self.actor = ctx.policy
        self.actor.set_std_range(cfg.std, cfg.std, cfg.std)
        self.critic = Critic(ctx.policy_spec.obs_dim)
        self.actor_opt = torch.optim.Adam(self.actor.net.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.start_rollouts()
        self.scaler = RunningReturnStd(cfg.n_envs)

    def rollout_step(self, obs):
        actions, logp = self.actor.sample(obs, self.ctx.generator)
        return actions, {"actions": actions}

    def policy_loss(self, obs, extras, adv, i):
        logp = self.actor.logprob(self.actor.mean(obs[i]), extras["actions"][i], reduce="sum")
        pg = -(logp * normalize(adv[i])).mean()
        return pg, {"pg_loss": pg.item(), "approx_kl": 0.0, "clipfrac": 0.0}

    def optimizers(self, warmup):
        return [self.critic_opt] if warmup else [self.actor_opt, self.critic_opt]
