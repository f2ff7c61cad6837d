"""Gaussian policy over action chunks: MLP mean (tanh-squashed by default), state-independent learnable std."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from bench.policies.nets import mlp, normal_logprob, run_on_device


@dataclass(frozen=True)
class GaussianConfig:
    actor_dims: tuple[int, ...] = (512, 512, 512)
    actor_activation: str = "mish"
    std_init: float = 0.1
    std_min: float = 0.01
    std_max: float = 0.2
    logprob_clip: tuple[float, float] = (-5.0, 2.0)  # of the mean log-prob, as DPPO's Gaussian baseline
    squash: bool = True  # tanh on the mean (DPPO's Gaussian); False for a standard PPO from scratch
    # one learned std per action dimension, shared over the chunk (DPPO's Gaussian_MLP), or one per
    # chunk element (Ta, Da) (this harness before the third fidelity review)
    std_shape: Literal["action", "chunk"] = "action"


class GaussianPolicy(nn.Module):
    def __init__(self, cfg: GaussianConfig, obs_dim: int, act_dim: int, horizon_steps: int, act_steps: int):
        super().__init__()
        self.cfg, self.act_steps, self.shape = cfg, act_steps, (horizon_steps, act_dim)
        self.net = mlp(obs_dim, cfg.actor_dims, horizon_steps * act_dim, cfg.actor_activation)
        shape = (act_dim,) if cfg.std_shape == "action" else (horizon_steps, act_dim)
        self.log_std = nn.Parameter(torch.full(shape, math.log(cfg.std_init)))
        self.nfe = 0  # actor forward passes, per sample

    def set_std_range(self, std_init: float, std_min: float, std_max: float) -> None:
        """Fine-tuning may use another std range than BC (e.g. from scratch)."""
        self.cfg = GaussianConfig(**{**self.cfg.__dict__, "std_min": std_min, "std_max": std_max})
        with torch.no_grad():
            self.log_std.fill_(math.log(std_init))

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        """obs (B, obs_dim) -> mean chunk (B, Ta, Da) (in [-1, 1] when squashed)."""
        self.nfe += obs.shape[0]
        out = run_on_device(self.net, obs).view(-1, *self.shape)
        return torch.tanh(out) if self.cfg.squash else out

    def to_device(self, device: str | torch.device) -> GaussianPolicy:
        """Move the mean network to `device`; the std parameter and sampling math stay on the CPU."""
        self.net.to(device)
        return self

    def std(self) -> torch.Tensor:
        """(Da,) or (Ta, Da) (cfg.std_shape): broadcasts against (B, Ta, Da) chunks."""
        return self.log_std.exp().clamp(self.cfg.std_min, self.cfg.std_max)

    def logprob(self, mean: torch.Tensor, actions: torch.Tensor, std: torch.Tensor | None = None,
                reduce: Literal["mean", "sum"] = "mean") -> torch.Tensor:
        """Log-prob of the executed (act_steps x Da) elements: (B,). `mean`: the mean over elements,
        clamped to logprob_clip (DPPO's Gaussian: the clamp acts on the mean, not per element);
        `sum`: the joint log-density, unclamped (standard PPO)."""
        std = self.std() if std is None else std
        lp = normal_logprob(actions, mean, std)
        lp = lp[:, : self.act_steps]
        if reduce == "sum":
            return lp.sum(dim=(1, 2))
        return lp.mean(dim=(1, 2)).clamp(*self.cfg.logprob_clip)

    def entropy(self) -> torch.Tensor:
        """Mean per-element entropy over the executed (act_steps x Da) elements."""
        std = self.std().expand(self.shape)[: self.act_steps]
        return (0.5 + 0.5 * math.log(2 * math.pi) + torch.log(std)).mean()

    def sample(self, obs, generator: torch.Generator | None = None, deterministic: bool = False,
               noise_clip: float | None = None, reduce: Literal["mean", "sum"] = "mean"):
        """-> (actions (B, Ta, Da), logprob (B,)). noise_clip: the standard-normal draw is clamped to
        +-noise_clip (DPPO's randn_clip_value), None = unclipped."""
        mean = self.mean(obs)
        if deterministic:
            return mean, torch.zeros(obs.shape[0])
        std = self.std()
        z = torch.randn(mean.shape, generator=generator)
        if noise_clip is not None:
            z = z.clamp(-noise_clip, noise_clip)
        a = mean + std * z
        return a, self.logprob(mean, a, std, reduce)

    def bc_loss(self, obs, a0, generator=None) -> torch.Tensor:
        return ((self.mean(obs) - a0) ** 2).mean()
