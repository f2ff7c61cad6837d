"""Diffusion policy: cosine schedule, eps-prediction, samplers with per-step Gaussian log-probs.

A sampler is a sequence of S transitions x_{t_j} -> x_{t_{j+1}} over timesteps t_0 = K-1 > ... >
t_S = -1 (clean). Every transition is Gaussian, N(mean_theta, std_j^2), so one pass records the chain
of S + 1 latents and each step's log-prob, and any stored transition can be re-scored in a batch
under current parameters (`step_logprob`). Step kinds: `ddpm` (ancestral posterior), `ddim` (eta,
step skipping), `sde` (VP-SDE Euler-Maruyama), `ode` (= ddim with eta 0).
"""

from __future__ import annotations

import contextlib
import copy
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

from bench.policies.nets import DenoiserMLP, DenoiserUNet1D, normal_logprob, run_on_device

Kind = Literal["ddpm", "ddim", "sde", "ode"]


def cosine_betas(K: int, s: float = 0.008) -> np.ndarray:
    """(K,) betas of the cosine schedule (Nichol & Dhariwal), clipped at 0.999, in float64."""
    x = np.linspace(0, K, K + 1)
    ab = np.cos(((x / K) + s) / (1 + s) * math.pi / 2) ** 2
    return np.clip(1 - ab[1:] / ab[:-1], 0, 0.999)


def predict_x0(x, eps, ab_t, clamp: bool = True):
    x0 = (x - torch.sqrt(1 - ab_t) * eps) / torch.sqrt(ab_t)
    return x0.clamp(-1, 1) if clamp else x0


def ddpm_step(x, eps, ab_t, ab_prev, clamp: bool = True):
    """DDPM posterior q(x_{t-1} | x_t, x0_hat): returns (mean, std). ab_* broadcast against x."""
    x0 = predict_x0(x, eps, ab_t, clamp)
    beta = 1 - ab_t / ab_prev
    mean = (beta * torch.sqrt(ab_prev) * x0 + (1 - ab_prev) * torch.sqrt(1 - beta) * x) / (1 - ab_t)
    var = beta * (1 - ab_prev) / (1 - ab_t)
    return mean, torch.sqrt(torch.clamp(var, min=1e-20))


def ddim_step(x, eps, ab_t, ab_prev, eta, clamp: bool = True, eps_from_x0: bool = True):
    """DDIM with eta (0 = ODE): returns (mean, std). eps_from_x0: the direction term uses the noise implied
    by the clamped x0_hat, eps' = (x - sqrt(ab_t) x0_hat) / sqrt(1 - ab_t), so both terms describe one
    consistent x0 (DPPO's DDIM; diffusers' use_clipped_model_output=True); False keeps the network's eps
    (diffusers' default). Beyond rounding they differ only where x0_hat was clamped."""
    x0 = predict_x0(x, eps, ab_t, clamp)
    if clamp and eps_from_x0:
        eps = (x - torch.sqrt(ab_t) * x0) / torch.sqrt(1 - ab_t)
    std = eta * torch.sqrt((1 - ab_prev) / (1 - ab_t) * (1 - ab_t / ab_prev))
    mean = torch.sqrt(ab_prev) * x0 + torch.sqrt(torch.clamp(1 - ab_prev - std**2, min=0)) * eps
    return mean, std


def sde_step(x, eps, ab_t, ab_prev):
    """Reverse VP-SDE, one Euler-Maruyama step of size beta_eff = 1 - ab_t/ab_prev: (mean, std)."""
    beta = 1 - ab_t / ab_prev
    score = -eps / torch.sqrt(1 - ab_t)
    return x + 0.5 * beta * x + beta * score, torch.sqrt(beta)


@dataclass(frozen=True)
class SamplerConfig:
    kind: Kind = "ddpm"
    steps: int | None = None  # sampler steps S; None = K (ddpm needs S = K)
    eta: float = 1.0  # ddim only
    min_sampling_std: float = 0.1  # std floor of stochastic steps in fine-tuning rollouts
    min_logprob_std: float = 0.1  # std floor used in log-probs
    noise_clip: float = 3.0
    logprob_clip: tuple[float, float] = (-5.0, 2.0)  # per element
    logprob_reduce: Literal["mean", "sum"] = "mean"  # over (act_steps x act_dim)
    ddim_eps: Literal["from_x0", "raw"] = "from_x0"  # ddim / ode direction term (`ddim_step`'s eps_from_x0)
    # which S of the K timesteps a skipping sampler visits: rounded linspace from K - 1, or DPPO's
    # "leading" DDIM grid (step ratio r = K // S: t = (S - 1) r, ..., r, 0; DSRL's base sampler)
    spacing: Literal["linspace", "leading"] = "linspace"


@dataclass
class Chain:
    """One sampling pass over B observations. S sampler steps."""

    actions: torch.Tensor  # (B, Ta, Da) = chain[:, -1] clamped to [-1, 1]: the executed chunk
    chain: torch.Tensor  # (B, S + 1, Ta, Da) latents x_{t_0} .. x_{t_S} exactly as sampled (unclamped)
    logprob: torch.Tensor | None  # (B, S) per-step log-probs (reduced), None in eval mode
    timesteps: torch.Tensor  # (S + 1,) long, t_S = -1


@dataclass
class NoiseChain:
    """A train-mode chain computed from given noises (`DiffusionPolicy.chain_from_noise`)."""

    actions: torch.Tensor  # (B, Ta, Da) x0 clamped to [-1, 1]: the executed chunk
    x0: torch.Tensor  # (B, Ta, Da) unclamped final latent (what the last step's log-prob scores)
    chain: torch.Tensor  # (B, S + 1, Ta, Da) latents x_{t_0} .. x_{t_S} (unclamped)
    last_mean: torch.Tensor  # (B, Ta, Da) mean of the last step, a function of every earlier step
    last_std: torch.Tensor  # (B, Ta, Da) its natural std: draws floor it at min_sampling_std, log-probs
    # at min_logprob_std
    timesteps: torch.Tensor  # (S + 1,)


@dataclass(frozen=True)
class DiffusionConfig:
    denoising_steps: int = 20  # K
    denoiser: Literal["mlp", "unet"] = "mlp"  # DPPO's DiffusionMLP, or a 1-D temporal U-Net for long chunks
    denoiser_dims: tuple[int, ...] = (512, 512, 512)  # MLP widths
    unet_dims: tuple[int, ...] = (64, 128, 256)  # U-Net channels per level
    time_dim: int = 16
    activation: str = "relu"
    residual: bool = True
    residual_style: Literal["dppo", "post"] = "dppo"  # dppo: DPPO's pre-activation ResidualMLP
    clamp_x0: bool = True
    # Matmul precision of the denoiser. bf16 runs its layers under torch.autocast (fp32 accumulation,
    # bf16 activations; ~2.7x faster updates on CPUs with AMX, ~0.4% relative error in eps). Rollout
    # and re-scoring use the same precision, so stored log-probs are re-scored exactly at unchanged
    # weights. Opt-in: it is part of the pretraining cache key, and fp32 is the reference.
    precision: Literal["fp32", "bf16"] = "fp32"


class DiffusionPolicy(nn.Module):
    def __init__(self, cfg: DiffusionConfig, obs_dim: int, act_dim: int, horizon_steps: int, act_steps: int):
        super().__init__()
        self.cfg, self.act_steps = cfg, act_steps
        if cfg.denoiser == "unet":
            self.net = DenoiserUNet1D(obs_dim, horizon_steps, act_dim, cfg.unet_dims)
        else:
            self.net = DenoiserMLP(obs_dim, horizon_steps, act_dim, cfg.denoiser_dims, cfg.time_dim,
                                   cfg.activation, cfg.residual, cfg.residual_style)
        ab = np.cumprod(1 - cosine_betas(cfg.denoising_steps))
        self.register_buffer("alphas_cumprod", torch.tensor(np.append(ab, 1.0), dtype=torch.float32))
        self.shape = (horizon_steps, act_dim)
        self.nfe = 0  # denoiser forward passes, per sample

    @property
    def K(self) -> int:
        return self.cfg.denoising_steps

    def timesteps(self, sc: SamplerConfig) -> torch.Tensor:
        """(S + 1,) descending timesteps ending at -1 (index -1 of alphas_cumprod is 1.0)."""
        S = sc.steps or self.K
        if sc.kind == "ddpm" and S != self.K:
            raise ValueError("ddpm sampling cannot skip steps; use kind='ddim'")
        if S == self.K:
            return torch.arange(self.K - 1, -2, -1)
        if sc.spacing == "leading":
            return torch.as_tensor([*range((S - 1) * (self.K // S), -1, -(self.K // S)), -1])
        ts = np.round(np.linspace(self.K - 1, -1, S + 1)).astype(np.int64)
        return torch.as_tensor(ts)

    def eps(self, x, t, obs, net: nn.Module | None = None) -> torch.Tensor:
        self.nfe += x.shape[0]
        net = net or self.net
        if self.cfg.precision == "fp32":
            return run_on_device(net, x, t, obs)
        with self.precision():
            return run_on_device(net, x, t, obs).float()

    def precision(self):
        """The denoiser's autocast context (a no-op for fp32). Nested inside one, the bf16 copies of
        the weights are made once for the whole block (autocast caches them until the outermost exit)."""
        if self.cfg.precision == "fp32":
            return contextlib.nullcontext()
        return torch.autocast(next(self.net.parameters()).device.type, dtype=torch.bfloat16)

    def to_device(self, device: str | torch.device) -> DiffusionPolicy:
        """Move the denoiser (the cost) to `device`; schedule buffers and sampling math stay on the CPU."""
        self.net.to(device)
        return self

    def step_dist(self, x, t, t_prev, obs, sc: SamplerConfig, stochastic: torch.Tensor | bool = True,
                  net: nn.Module | None = None):
        """Mean and natural std of p(x_{t_prev} | x_t, s). x (B, Ta, Da); t, t_prev (B,) long."""
        eps = self.eps(x, t, obs, net)
        ab_t = self.alphas_cumprod[t].view(-1, 1, 1)
        ab_prev = self.alphas_cumprod[t_prev].view(-1, 1, 1)
        clamp, from_x0 = self.cfg.clamp_x0, sc.ddim_eps == "from_x0"
        if sc.kind == "ddpm":
            mean, std = ddpm_step(x, eps, ab_t, ab_prev, clamp)
        elif sc.kind == "sde":
            mean, std = sde_step(x, eps, ab_t, ab_prev)
        else:
            mean, std = ddim_step(x, eps, ab_t, ab_prev, 0.0 if sc.kind == "ode" else sc.eta, clamp, from_x0)
        if stochastic is not True:  # deterministic steps take DDPM's mean, else the ODE's (DDIM eta = 0)
            det_mean = mean if sc.kind in ("ddpm", "ode") else ddim_step(x, eps, ab_t, ab_prev, 0.0, clamp, from_x0)[0]
            stoch = torch.as_tensor(stochastic, device=x.device)
            stoch = stoch.view(-1, 1, 1) if stoch.dim() else stoch
            mean = torch.where(stoch, mean, det_mean)
            std = torch.where(stoch, std, torch.zeros_like(std))
        return mean, std.expand_as(mean)

    def gaussian_logprob(self, x_next, mean, std, sc: SamplerConfig) -> torch.Tensor:
        """Reduced log N(x_next; mean, max(std, min_logprob_std)^2) over executed steps: (B,). `std` is the
        step's natural std: the sampling floor (min_sampling_std) shapes the draws, never the likelihood
        (DPPO's get_logprobs)."""
        std = torch.clamp(std, min=sc.min_logprob_std)
        lp = normal_logprob(x_next, mean, std)
        lp = lp.clamp(*sc.logprob_clip)[:, : self.act_steps]
        return lp.mean(dim=(1, 2)) if sc.logprob_reduce == "mean" else lp.sum(dim=(1, 2))

    def sample(self, obs, sc: SamplerConfig, train: bool = True, generator: torch.Generator | None = None,
               stochastic_mask: np.ndarray | None = None, init_noise: torch.Tensor | None = None,
               frozen: nn.Module | None = None, n_frozen: int = 0, record_logprob: bool = True,
               timesteps: torch.Tensor | None = None) -> Chain:
        """Sample action chunks for obs (B, obs_dim), batched over B.

        train=True: fine-tuning rollout (std floored at min_sampling_std on stochastic steps, per-step
        log-probs recorded). train=False: evaluation (std floor 1e-3, no noise at the last step).
        stochastic_mask (S,) bool: steps with False are deterministic (mean only, std 0); with
        sc.kind == 'ode' every step is (no std floor, no noise: a deterministic map of init_noise).
        frozen/n_frozen: the first n_frozen steps run `frozen` (DPPO's frozen pretrained copy).
        timesteps: (S + 1,) a custom descending sequence ending at -1 (e.g. MixGRPO-Flash).
        """
        with self.precision():  # bf16: the weights are cast once per call, not once per step
            return self._sample(obs, sc, train, generator, stochastic_mask, init_noise, frozen, n_frozen,
                                record_logprob, timesteps)

    def _sample(self, obs, sc, train, generator, stochastic_mask, init_noise, frozen, n_frozen, record_logprob,
                timesteps) -> Chain:
        ts = self.timesteps(sc) if timesteps is None else timesteps
        S, B = len(ts) - 1, obs.shape[0]
        x = init_noise if init_noise is not None else torch.randn(B, *self.shape, generator=generator)
        chain, logps = [x], []
        for j in range(S):
            # an ODE chain has no step noise at all: no std floor applies to it
            stoch = sc.kind != "ode" and (True if stochastic_mask is None else bool(stochastic_mask[j]))
            t = ts[j].expand(B)
            net = frozen if j < n_frozen else None
            mean, natural_std = self.step_dist(x, t, ts[j + 1].expand(B), obs, sc, stoch, net)
            if train and stoch:
                std = torch.clamp(natural_std, min=sc.min_sampling_std)
            elif not train:
                floored = torch.clamp(natural_std, min=1e-3) * float(stoch)
                std = torch.zeros_like(natural_std) if j == S - 1 else floored
            else:
                std = natural_std
            z = torch.randn(x.shape, generator=generator).clamp(-sc.noise_clip, sc.noise_clip)
            x_next = mean + std * z
            if train and record_logprob:  # scored with the natural std, floored at min_logprob_std only
                logps.append(self.gaussian_logprob(x_next, mean, natural_std, sc) if stoch else torch.zeros(B))
            x = x_next
            chain.append(x)
        # the chain keeps the unclamped final latent (what its last log-prob scores); only the executed
        # action is clamped
        return Chain(x.clamp(-1, 1), torch.stack(chain, 1), torch.stack(logps, 1) if logps else None, ts)

    def draw_noise(self, B: int, sc: SamplerConfig, generator: torch.Generator | None = None,
                   timesteps: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Pre-sample every noise of one train-mode chain: x_init (B, Ta, Da) ~ N(0, I) and per-step
        z (B, S, Ta, Da) ~ N(0, I) clamped to +-noise_clip (as `sample` clamps its step noise)."""
        S = len(self.timesteps(sc) if timesteps is None else timesteps) - 1
        x_init = torch.randn(B, *self.shape, generator=generator)
        z = torch.randn(B, S, *self.shape, generator=generator).clamp(-sc.noise_clip, sc.noise_clip)
        return x_init, z

    def chain_from_noise(self, obs, x_init, noise, sc: SamplerConfig,
                         timesteps: torch.Tensor | None = None) -> NoiseChain:
        """The fine-tuning sampler as a deterministic map of its noises (NCDPO): x_{t_0} = x_init,
        x_{t_{j+1}} = mean_theta(x_{t_j}, s) + max(std_j, min_sampling_std) z_j for every step j.
        Differentiable through every step (the autograd graph is kept unless called under no_grad /
        inference_mode). obs (B, obs_dim); x_init (B, Ta, Da); noise (B, S, Ta, Da)."""
        ts = self.timesteps(sc) if timesteps is None else timesteps
        S, B = len(ts) - 1, obs.shape[0]
        if noise.shape[1] != S:
            raise ValueError(f"noise has {noise.shape[1]} steps, the sampler {S}")
        x, chain = x_init, [x_init]
        mean = std = x_init
        for j in range(S):
            mean, std = self.step_dist(x, ts[j].expand(B), ts[j + 1].expand(B), obs, sc)
            x = mean + torch.clamp(std, min=sc.min_sampling_std) * noise[:, j]
            chain.append(x)
        return NoiseChain(x.clamp(-1, 1), x, torch.stack(chain, 1), mean, std, ts)

    def step_logprob(self, obs, x, x_next, j, sc: SamplerConfig, net: nn.Module | None = None,
                     timesteps: torch.Tensor | None = None):
        """Re-score stored transitions under current parameters. obs (B, obs_dim); x, x_next
        (B, Ta, Da); j (B,) sampler-step indices -> (logprob (B,), mean (B, Ta, Da), sampling std (B, Ta, Da),
        the natural std floored at min_sampling_std)."""
        ts = self.timesteps(sc) if timesteps is None else timesteps
        mean, std = self.step_dist(x, ts[j], ts[j + 1], obs, sc, True, net)
        std_s = torch.clamp(std, min=sc.min_sampling_std)
        return self.gaussian_logprob(x_next, mean, std, sc), mean, std_s

    def bc_loss(self, obs, a0, generator: torch.Generator | None = None) -> torch.Tensor:
        """Denoising loss MSE(eps, eps_theta(sqrt(ab) a0 + sqrt(1 - ab) eps, k, s)), k uniform."""
        B = a0.shape[0]
        k = torch.randint(0, self.K, (B,), generator=generator)
        noise = torch.randn(a0.shape, generator=generator)
        ab = self.alphas_cumprod[k].view(-1, 1, 1)
        xk = torch.sqrt(ab) * a0 + torch.sqrt(1 - ab) * noise
        return ((self.eps(xk, k, obs) - noise) ** 2).mean()

    def frozen_copy(self) -> nn.Module:
        net = copy.deepcopy(self.net).eval()
        for p in net.parameters():
            p.requires_grad_(False)
        return net
