"""Networks: MLPs, DPPO's residual MLP, the MLP denoiser with sinusoidal time embedding, critics, a 1-D U-Net."""

from __future__ import annotations

import functools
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
    return MLP(*layers)


_FUNCTIONAL = {nn.ReLU: torch.relu, nn.Mish: nn.functional.mish, nn.Tanh: torch.tanh,
               nn.GELU: nn.functional.gelu}


class MLP(nn.Sequential):
    """The Sequential that mlp() builds (same modules, same state_dict keys), with a forward that
    calls the same kernels directly: with small batches (rollouts, SB3-sized minibatches) the
    per-module call overhead costs as much as the arithmetic."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self:
            if isinstance(layer, nn.Linear):
                x = nn.functional.linear(x, layer.weight, layer.bias)
                continue
            block = layer.inner if isinstance(layer, Residual) else layer
            lin, act = block[0], block[1]
            h = _FUNCTIONAL[type(act)](nn.functional.linear(x, lin.weight, lin.bias))
            x = x + h if block is not layer else h
        return x


LOG_2PI = math.log(2 * math.pi)


def normal_logprob(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Elementwise log N(x; mean, std^2) (every family's per-element Gaussian log-density)."""
    return -((x - mean) ** 2) / (2 * std**2) - torch.log(std) - 0.5 * LOG_2PI


@functools.cache
def _cuda_present() -> bool:
    return torch.cuda.is_available()


def run_on_device(net: nn.Module, *args: torch.Tensor) -> torch.Tensor:
    """net(*args) on the device that holds net's parameters; the output comes back to the device of
    args[0] (autograd flows through both copies). Networks may live on a GPU while rollout buffers,
    random draws and per-sample math stay on the CPU; on one device this is a plain call."""
    if not _cuda_present():  # the common CPU-only case: skip the device lookup (it walks the modules)
        return net(*args)
    dev, home = next(net.parameters()).device, args[0].device
    if dev == home:
        return net(*args)
    return net(*(a.to(dev) for a in args)).to(home)


class PreActivationBlock(nn.Module):
    """x + W_n act(... W_1 act(x)): DPPO's pre-activation residual block, two layers (its
    TwoLayerPreActivationResNetLinear, no normalization) or one (below)."""

    def __init__(self, dim: int, activation: str, layers: int = 2):
        super().__init__()
        self.linears = nn.ModuleList(nn.Linear(dim, dim) for _ in range(layers))
        self.act = ACTIVATIONS[activation]()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        for lin in self.linears:
            h = lin(self.act(h))
        return x + h


class ResidualMLP(nn.Module):
    """DPPO's ResidualMLP: Linear(in, h) -> two-layer pre-activation blocks over the remaining
    len(dims) - 1 hidden layers -> Linear(h, out); no activation right after the first layer or before
    the last (the blocks carry them). dims are the hidden widths, all equal: (512, 512, 512) is one
    block. DPPO accepts only an odd count; with an even one the last block here has one layer."""

    def __init__(self, in_dim: int, dims: tuple[int, ...], out_dim: int, activation: str = "mish"):
        super().__init__()
        if len(set(dims)) != 1:
            raise ValueError(f"a DPPO residual MLP needs equal widths, got {tuple(dims)} "
                             "(or set its residual style to 'post')")
        h, rest = dims[0], len(dims) - 1
        self.inp = nn.Linear(in_dim, h)
        self.blocks = nn.Sequential(*(PreActivationBlock(h, activation, min(2, rest - i)) for i in range(0, rest, 2)))
        self.out = nn.Linear(h, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.blocks(self.inp(x)))


def body_mlp(in_dim: int, dims: tuple[int, ...], out_dim: int, activation: str, residual: bool,
             style: str = "dppo") -> nn.Module:
    """The network behind denoisers and critics: with `residual`, DPPO's pre-activation ResidualMLP
    (style "dppo") or this harness's earlier post-activation skips (style "post", `mlp(residual=True)`);
    without, a plain MLP."""
    if residual and style == "dppo":
        return ResidualMLP(in_dim, dims, out_dim, activation)
    if style not in ("dppo", "post"):
        raise ValueError(f"unknown residual style {style!r}; accepted: dppo, post")
    return mlp(in_dim, dims, out_dim, activation, residual)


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
    """eps_theta(x_k, k, s): input [flattened chunk, time embedding, flattened obs history]; the body is
    DPPO's DiffusionMLP (`body_mlp`: residual style "dppo") or the earlier post-activation MLP."""

    def __init__(self, obs_dim: int, horizon_steps: int, act_dim: int, dims: tuple[int, ...],
                 time_dim: int = 16, activation: str = "relu", residual: bool = True, residual_style: str = "dppo"):
        super().__init__()
        self.shape = (horizon_steps, act_dim)
        self.time = nn.Sequential(SinusoidalEmbedding(time_dim), nn.Linear(time_dim, 2 * time_dim), nn.Mish(),
                                  nn.Linear(2 * time_dim, time_dim))
        self.body = body_mlp(horizon_steps * act_dim + time_dim + obs_dim, dims, horizon_steps * act_dim,
                             activation, residual, residual_style)

    def forward(self, x: torch.Tensor, t: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """x (B, Ta, Da), t (B,) int, obs (B, obs_dim) -> eps (B, Ta, Da)."""
        h = torch.cat([x.flatten(1), self.time(t), obs.flatten(1)], dim=-1)
        return self.body(h).view(-1, *self.shape)


class Critic(nn.Module):
    """V(s): a plain MLP, or with `residual` DPPO's CriticObs(residual_style=True) (`ResidualMLP`)."""

    def __init__(self, obs_dim: int, dims: tuple[int, ...] = (256, 256, 256), activation: str = "mish",
                 residual: bool = False):
        super().__init__()
        self.net = body_mlp(obs_dim, dims, 1, activation, residual)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs (B, obs_dim) -> V (B,), on obs's device whichever device holds the critic."""
        return run_on_device(self.net, obs).squeeze(-1)


class _FiLMBlock(nn.Module):
    """Two Conv1d-GroupNorm-Mish layers; the condition scales and shifts the first one's output."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        g = min(groups, c_out)
        self.conv1 = nn.Sequential(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(g, c_out),
                                   nn.Mish())
        self.conv2 = nn.Sequential(nn.Conv1d(c_out, c_out, kernel, padding=kernel // 2), nn.GroupNorm(g, c_out),
                                   nn.Mish())
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x, cond):
        scale, shift = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        return self.conv2(self.conv1(x) * (1 + scale) + shift) + self.skip(x)


class DenoiserUNet1D(nn.Module):
    """1-D temporal U-Net over the action chunk (after Chi et al.'s Diffusion Policy), conditioned by
    FiLM on [time embedding, obs]; for longer chunks. Levels halve the chunk length while it is > 1."""

    def __init__(self, obs_dim: int, horizon_steps: int, act_dim: int, dims: tuple[int, ...] = (64, 128, 256),
                 time_dim: int = 32, kernel: int = 5, groups: int = 8):
        super().__init__()
        self.shape = (horizon_steps, act_dim)
        self.time = nn.Sequential(SinusoidalEmbedding(time_dim), nn.Linear(time_dim, 4 * time_dim), nn.Mish(),
                                  nn.Linear(4 * time_dim, time_dim))
        cond = time_dim + obs_dim
        chans = [act_dim, *dims]
        self.down = nn.ModuleList(_FiLMBlock(a, b, cond, kernel, groups) for a, b in zip(chans[:-1], chans[1:]))
        self.mid = _FiLMBlock(dims[-1], dims[-1], cond, kernel, groups)
        self.up = nn.ModuleList(_FiLMBlock(a + b, a, cond, kernel, groups) for a, b in zip(dims[:-1], dims[1:]))
        self.out = nn.Conv1d(dims[0], act_dim, 1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """x (B, Ta, Da), t (B,), obs (B, obs_dim) -> eps (B, Ta, Da)."""
        cond = torch.cat([self.time(t), obs.flatten(1)], dim=-1)
        h, skips = x.transpose(1, 2), []
        for i, block in enumerate(self.down):
            h = block(h, cond)
            if i < len(self.down) - 1:
                skips.append(h)
                h = nn.functional.max_pool1d(h, 2, ceil_mode=True) if h.shape[-1] > 1 else h
        h = self.mid(h, cond)
        for block in reversed(self.up):
            skip = skips.pop()
            h = nn.functional.interpolate(h, size=skip.shape[-1], mode="nearest")
            h = block(torch.cat([h, skip], dim=1), cond)
        return self.out(h).transpose(1, 2)
