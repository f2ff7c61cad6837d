"""Networks: MLPs, DPPO-style residual MLP denoiser with sinusoidal time embedding, critic."""

from __future__ import annotations

import math

import torch
from torch import nn

ACTIVATIONS = {"relu": nn.ReLU, "mish": nn.Mish, "tanh": nn.Tanh, "gelu": nn.GELU}


def mlp(in_dim: int, dims: tuple[int, ...], out_dim: int, activation: str = "mish",
        residual: bool = False) -> nn.Module:
    """Linear-act stacks; with `residual`, equal-width layers after the first get skip connections."""
    act = ACTIVATIONS[activation]
    layers: list[nn.Module] = []
    prev = in_dim
    for i, d in enumerate(dims):
        block = nn.Sequential(nn.Linear(prev, d), act())
        layers.append(Residual(block) if residual and i > 0 and d == prev else block)
        prev = d
    layers.append(nn.Linear(prev, out_dim))
    return nn.Sequential(*layers)


class Residual(nn.Module):
    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner = inner

    def forward(self, x):
        return x + self.inner(x)


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """t (B,) -> (B, dim)."""
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000) * torch.arange(half, device=t.device) / max(half - 1, 1))
        arg = t.float()[:, None] * freqs[None]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class DenoiserMLP(nn.Module):
    """eps_theta(x_k, k, s): input [flattened chunk, time embedding, flattened obs history]."""

    def __init__(self, obs_dim: int, horizon_steps: int, act_dim: int, dims: tuple[int, ...],
                 time_dim: int = 16, activation: str = "relu", residual: bool = True):
        super().__init__()
        self.shape = (horizon_steps, act_dim)
        self.time = nn.Sequential(SinusoidalEmbedding(time_dim), nn.Linear(time_dim, 2 * time_dim), nn.Mish(),
                                  nn.Linear(2 * time_dim, time_dim))
        self.body = mlp(horizon_steps * act_dim + time_dim + obs_dim, dims, horizon_steps * act_dim,
                        activation, residual)

    def forward(self, x: torch.Tensor, t: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """x (B, Ta, Da), t (B,) int, obs (B, obs_dim) -> eps (B, Ta, Da)."""
        h = torch.cat([x.flatten(1), self.time(t), obs.flatten(1)], dim=-1)
        return self.body(h).view(-1, *self.shape)


class Critic(nn.Module):
    def __init__(self, obs_dim: int, dims: tuple[int, ...] = (256, 256, 256), activation: str = "mish"):
        super().__init__()
        self.net = mlp(obs_dim, dims, 1, activation)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs (B, obs_dim) -> V (B,)."""
        return self.net(obs).squeeze(-1)
