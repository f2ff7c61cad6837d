"""DSRL-SAC (Wagenmaker et al. 2025): plain SAC whose action is the initial noise w of the frozen
diffusion policy's deterministic DDIM sampler. The env the SAC agent sees steps the base policy from w;
the critic Q(s, w / bound) learns in noise space from replayed noises, so no update runs the base
policy (cheaper than DSRL-NA, less sample-efficient by the paper's account).

Everything else is DSRL-NA's (methods/dsrl.py): the noise actor, the base sampler, the schedule; the
noise box is the reference's `action_magnitude` 1.5, and the warm-up draws w ~ N(0, I) clipped to it.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from bench import QEnsemble, register_method
from methods.dsrl import DSRL, DSRLConfig


@dataclass(frozen=True)
class DSRLSACConfig(DSRLConfig):
    noise_bound: float = 1.5  # train.action_magnitude
    buffer_size: int = 20_000_000
    noise_critic_steps: int = 0  # no noise critic to distil


@register_method("dsrl_sac")
class DSRLSAC(DSRL):
    Config = DSRLSACConfig
    presets = {k: {f: v for f, v in p.items() if f != "noise_critic_steps"} for k, p in DSRL.presets.items()}

    def build_critics(self, obs_dim, n_noise):
        cfg = self.cfg
        self.critic = QEnsemble(obs_dim, n_noise, cfg.n_critics, cfg.net_dims, cfg.activation, cfg.layer_norm)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr)

    def stored_shape(self):
        return self.shape  # the noise, scaled to [-1, 1] (SB3 stores scaled actions)

    def store(self, chunk, noise):
        return noise / self.cfg.noise_bound

    def warmup_step(self, obs):
        w = torch.randn(obs.shape[0], *self.shape, generator=self.ctx.generator)
        w = w.clamp(-self.cfg.noise_bound, self.cfg.noise_bound)
        chunk = self.denoise(obs, w)
        return chunk, self.store(chunk, w)

    def next_q(self, next_obs, w_next):
        return self.critic_target(next_obs, w_next / self.cfg.noise_bound)

    def noise_critic(self):
        return self.critic

    def after_updates(self, n):
        return {}  # no noise critic to distil
