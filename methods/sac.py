"""SAC (Haarnoja et al. 2018) as the off-policy Gaussian baseline: a tanh-squashed Gaussian actor over
the executed action chunk, clipped double-Q critics with Polyak targets, and a learned temperature with
target entropy -dim(A). Every value follows SB3's SAC (defaults below); one chunk transition is one
SAC transition (gamma per chunk step, `utd` updates per transition).

From the shared Gaussian checkpoint (`init=pretrained`): the actor's mean is the pretrained network's
(pre-squash) output, its state-dependent log-std a new linear head on the same trunk, started at a
constant std (`std_init`); the warm-up collects with this actor and the first `critic_warmup_updates`
updates train only the critics. `init=scratch` is a standard SAC: SB3's 256 x 256 ReLU actor, uniform
random warm-up actions.

The template (bench.offpolicy) holds the replay buffer, warm-up and update schedule.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Literal

import torch

from bench import (
    OffPolicyMethod,
    QEnsemble,
    Temperature,
    combine_q,
    descend,
    ensemble_mse,
    polyak,
    register_method,
    squashed_sample,
    td_target,
)


@dataclass(frozen=True)
class SACConfig:
    init: Literal["pretrained", "scratch"] = "pretrained"
    n_envs: int = 1  # SB3: one env
    n_steps: int = 1  # chunk steps per env between update rounds (SB3 train_freq 1)
    utd: float = 1.0  # gradient updates per chunk transition (SB3 gradient_steps 1)
    batch_size: int = 256
    buffer_size: int = 1_000_000  # chunk transitions
    learning_starts: int = 100  # transitions collected before the first update (SB3: 100)
    lr: float = 3e-4  # actor, critics and temperature (SB3: one shared value)
    gamma: float = 0.99  # per chunk step
    tau: float = 0.005
    n_critics: int = 2
    critic_dims: tuple[int, ...] = (256, 256)
    critic_activation: str = "relu"
    alpha_init: float = 1.0  # SB3 ent_coef="auto": initial alpha 1
    target_entropy: float | None = None  # None: -dim(executed chunk) (SB3 "auto")
    std_init: float = 0.1  # pretrained only: the new log-std head's constant start (the BC policy's std)
    critic_warmup_updates: int = 0  # pretrained only: first updates train the critics alone
    reward_scale: float = 1.0


@register_method("sac")
class SAC(OffPolicyMethod):
    Config = SACConfig
    policy_family = "gaussian"
    eval_sampler = "gaussian-mean"
    transient = (*OffPolicyMethod.transient, "actor_params")
    presets = {
        # a small fine-tuning temperature and a critic fitted before the pretrained actor moves: with SB3's
        # alpha = 1 the entropy bonus alone would spread the BC policy before any critic knows the task
        "manipulation": {"learning_starts": 6_004, "critic_warmup_updates": 2_000, "alpha_init": 0.01},
        "locomotion": {"learning_starts": 8_004, "critic_warmup_updates": 2_000, "alpha_init": 0.01},
        "toy": {"learning_starts": 32, "critic_warmup_updates": 16, "alpha_init": 0.01, "n_envs": 4, "utd": 0.25},
        "init:scratch": {"alpha_init": 1.0, "critic_warmup_updates": 0},
    }
    config_ranges = {"utd": (1e-3, 100.0), "tau": (0.0, 1.0), "alpha_init": (1e-8, 1e3)}
    scratch_policy = {"actor_dims": (256, 256), "actor_activation": "relu", "squash": True}

    def __init__(self, cfg: SACConfig, ctx):
        super().__init__(cfg, ctx)
        if not ctx.policy.cfg.squash:
            raise ValueError("SAC needs the tanh-squashed Gaussian policy (policy.squash=True)")
        self.policy = ctx.policy
        H, Da = self.policy.shape
        self.n_exec = ctx.policy_spec.act_steps * Da  # executed chunk elements: the critics' action input
        self.log_std_head = torch.nn.Linear(self.policy.net[-1].in_features, H * Da)
        if ctx.pretrained:  # a constant std to start: the BC mean is unchanged in the warm-up rollouts
            torch.nn.init.zeros_(self.log_std_head.weight)
            torch.nn.init.constant_(self.log_std_head.bias, math.log(cfg.std_init))
        self.critic = QEnsemble(ctx.policy_spec.obs_dim, self.n_exec, cfg.n_critics, cfg.critic_dims,
                                cfg.critic_activation)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.temperature = Temperature(cfg.alpha_init)
        self.target_entropy = -float(self.n_exec) if cfg.target_entropy is None else cfg.target_entropy
        self.actor_params = [*self.policy.net.parameters(), *self.log_std_head.parameters()]
        self.actor_opt = torch.optim.Adam(self.actor_params, lr=cfg.lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam(self.temperature.parameters(), lr=cfg.lr)
        self.start_replay((ctx.policy_spec.act_steps, Da))

    def dist(self, obs):
        """-> (mu, log std) (B, H * Da) of the pre-squash Gaussian."""
        self.policy.nfe += obs.shape[0]
        h = self.policy.net[:-1](obs)
        return self.policy.net[-1](h), self.log_std_head(h).clamp(-20.0, 2.0)

    def act_sample(self, obs):
        """-> (chunk (B, H, Da) in [-1, 1], log pi of its executed elements (B,)), reparameterized."""
        mu, log_std = self.dist(obs)
        a_exec, logp = squashed_sample(mu[:, : self.n_exec], log_std[:, : self.n_exec], self.ctx.generator)
        rest = torch.tanh(mu[:, self.n_exec:])  # steps never executed: the mean, no entropy
        return torch.cat([a_exec, rest], 1).view(-1, *self.policy.shape), logp

    def explore_step(self, obs):
        chunk, _ = self.act_sample(obs)
        return chunk, chunk[:, : self.ctx.policy_spec.act_steps]

    def warmup_step(self, obs):
        if self.ctx.pretrained:
            return self.explore_step(obs)
        chunk = torch.rand(obs.shape[0], *self.policy.shape, generator=self.ctx.generator) * 2 - 1
        return chunk, chunk[:, : self.ctx.policy_spec.act_steps]

    def executed(self, chunk):
        return chunk[:, : self.ctx.policy_spec.act_steps].flatten(1)

    def update(self, b):
        cfg = self.cfg
        warmup = self.updates < cfg.critic_warmup_updates
        alpha = self.temperature.alpha  # this update's coefficient, read before its own step (as SB3)
        stats = {"alpha": alpha.item(), "alpha_loss": 0.0, "entropy": 0.0, "actor_loss": 0.0}
        if not warmup:
            chunk_pi, logp = self.act_sample(b.obs)
            alpha_loss = self.temperature.loss(logp, self.target_entropy)
            stats.update(alpha_loss=descend(alpha_loss, self.alpha_opt), entropy=-logp.mean().item())
        with torch.no_grad():
            next_chunk, next_logp = self.act_sample(b.next_obs)
            next_q = combine_q(self.critic_target(b.next_obs, self.executed(next_chunk))) - alpha * next_logp
            y = td_target(b.reward, b.terminated, cfg.gamma, next_q)
        q = self.critic(b.obs, b.act)
        critic_loss = ensemble_mse(q, y)
        stats.update(critic_loss=descend(critic_loss, self.critic_opt), q=q.mean().item())
        if not warmup:
            actor_loss = (alpha * logp - combine_q(self.critic(b.obs, self.executed(chunk_pi)))).mean()
            stats["actor_loss"] = descend(actor_loss, self.actor_opt)
        polyak(self.critic_target, self.critic, cfg.tau)
        return stats
