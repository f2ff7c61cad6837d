"""Flow-matching policy: conditional flow matching on the linear path, velocity prediction, Euler ODE.

Time convention (one for every flow method here): t = 0 is noise, t = 1 the action chunk.
    x_t = t a + (1 - t) eps,  eps ~ N(0, I),  target velocity u = a - eps.
Sampling integrates dx/dt = v_theta(x, t, s) with K Euler steps of dt = 1/K from x_0 ~ N(0, I); each
step's result is clamped to the action box [-1, 1] (ReinFlow's `clip_intermediate_actions`), so the
executed chunk is the last latent. Steps are evaluated at t_i = i/K (`time_grid="euler"`) or, as
ReinFlow's released sampler, at t_i = i/(K-1) with the same dt (`time_grid="linspace"`).

Shapes: obs (B, obs_dim) normalized and history-stacked; chunks (B, Ta, Da) normalized.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from bench.policies.nets import DenoiserMLP, run_on_device


@dataclass(frozen=True)
class FlowConfig:
    # Field names carry a flow_ prefix so that `--set policy.X` names one family's setting only.
    flow_steps: int = 4  # K Euler steps (ReinFlow's gym and robomimic-state configs; 10 is FPO's)
    flow_dims: tuple[int, ...] = (512, 512, 512)  # residual MLP widths (ReinFlow gym)
    flow_time_dim: int = 16
    flow_activation: str = "relu"
    flow_residual: bool = True
    flow_residual_style: Literal["dppo", "post"] = "dppo"  # dppo: the ResidualMLP of ReinFlow's FlowMLP
    time_grid: Literal["euler", "linspace"] = "euler"


class FlowPolicy(nn.Module):
    """v_theta(x_t, t, s) with DPPO's residual MLP as the velocity network, as ReinFlow's FlowMLP
    (input [chunk, time embedding of t in [0, 1], obs], output a velocity chunk)."""

    def __init__(self, cfg: FlowConfig, obs_dim: int, act_dim: int, horizon_steps: int, act_steps: int):
        super().__init__()
        self.cfg, self.act_steps, self.shape = cfg, act_steps, (horizon_steps, act_dim)
        self.net = DenoiserMLP(obs_dim, horizon_steps, act_dim, cfg.flow_dims, cfg.flow_time_dim,
                               cfg.flow_activation, cfg.flow_residual, cfg.flow_residual_style)
        self.nfe = 0  # velocity-network forward passes, per sample

    @property
    def K(self) -> int:
        return self.cfg.flow_steps

    def times(self) -> torch.Tensor:
        """(K,) float times t_i at which the Euler steps evaluate the velocity; every step has dt = 1/K."""
        K = self.K
        if self.cfg.time_grid == "linspace":
            return torch.linspace(0, 1, K)
        return torch.arange(K, dtype=torch.float32) / K

    def to_device(self, device: str | torch.device) -> FlowPolicy:
        self.net.to(device)
        return self

    def velocity(self, x: torch.Tensor, t: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """x (B, Ta, Da), t (B,) float in [0, 1], obs (B, obs_dim) -> v (B, Ta, Da)."""
        self.nfe += x.shape[0]
        return run_on_device(self.net, x, t, obs)

    def time_embedding(self, t: torch.Tensor) -> torch.Tensor:
        """t (B,) -> (B, flow_time_dim): the velocity network's own embedding of t (ReinFlow's noise
        network reads it, detached)."""
        return run_on_device(self.net.time, t)

    def euler_mean(self, x: torch.Tensor, i: int, obs: torch.Tensor) -> torch.Tensor:
        """One Euler step from x at step i, clamped to [-1, 1]: (B, Ta, Da)."""
        t = self.times()[i].expand(x.shape[0])
        return (x + self.velocity(x, t, obs) / self.K).clamp(-1, 1)

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None, deterministic: bool = True,
               init_noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The ODE sampler: -> (actions (B, Ta, Da) in [-1, 1], chain (B, K + 1, Ta, Da) of latents x_0..x_K).
        The flow has no step noise; all randomness is the start x_0 ~ N(0, I) (or init_noise), as the
        diffusion samplers start from noise. `deterministic` is accepted so that every family acts
        through one call (`bench.export.act_with`); it changes nothing here."""
        B = obs.shape[0]
        x = init_noise if init_noise is not None else torch.randn(B, *self.shape, generator=generator)
        chain = [x]
        for i in range(self.K):
            x = self.euler_mean(x, i, obs)
            chain.append(x)
        return x, torch.stack(chain, 1)

    def cfm_losses(self, obs: torch.Tensor, actions: torch.Tensor, t: torch.Tensor, eps: torch.Tensor,
                   executed_only: bool = True, target: Literal["velocity", "eps"] = "velocity") -> torch.Tensor:
        """Per-draw conditional flow-matching losses averaged over the chunk's elements (its executed
        steps with executed_only). target="velocity": ||v_theta(x_t, t, s) - (a - eps)||^2;
        target="eps": the error of the noise the velocity implies, eps_hat = x_t - t v_theta, i.e.
        ||eps_hat - eps||^2 = t^2 ||v_theta - (a - eps)||^2 (zero weight at pure noise, t = 0).
        obs (B, obs_dim), actions (B, Ta, Da), t (B, N) float, eps (B, N, Ta, Da) -> (B, N)."""
        B, N = t.shape
        a = actions[:, None].expand(B, N, *self.shape)
        x_t = t[..., None, None] * a + (1 - t[..., None, None]) * eps
        v = self.velocity(x_t.flatten(0, 1), t.flatten(), obs.repeat_interleave(N, 0)).view(B, N, *self.shape)
        err = (v - (a - eps)) ** 2
        if target == "eps":
            err = t[..., None, None] ** 2 * err
        if executed_only:
            err = err[:, :, : self.act_steps]
        return err.mean(dim=(2, 3))

    def bc_loss(self, obs, a0, generator: torch.Generator | None = None) -> torch.Tensor:
        """Behaviour cloning: the CFM loss with t ~ U[0, 1) and eps ~ N(0, I), one draw per sample, over
        the whole chunk."""
        B = a0.shape[0]
        t = torch.rand(B, 1, generator=generator)
        eps = torch.randn(B, 1, *self.shape, generator=generator)
        return self.cfm_losses(obs, a0, t, eps, executed_only=False).mean()
