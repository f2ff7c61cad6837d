"""MixGRPO (Li et al. 2025): GRPO where only a sliding window of w consecutive denoising steps is
stochastic (SDE) and trained; every other step is the deterministic ODE (DDIM eta = 0).

As the reference training script: the window never covers the last denoising step, group members
share the initial noise (`init_same_noise`), the KL term is to the rollout (old) policy with weight 0
(`kl_coeff 0`), and the policy is evaluated with the deterministic ODE sampler it mostly runs.
Window schedules: `progressive` (start advances by `window_stride` every `window_tau` iterations and
rolls back to 0 past the end), `random` (seeded per iteration), `frozen` (fixed at `window_start`).
`window_tau = None` scales the paper's schedule to the trial: the paper moves the window every 25 of
its 300 training steps, so here every 1/12 of the trial's planned iterations.
MixGRPO-Flash (`flash=true`): after the window, the remaining ODE steps are integrated with fewer,
larger DDIM jumps (`flash_compress` of them). The paper uses 2nd-order DPM-Solver++ there; a DDIM
jump is our variant.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from bench import SamplerConfig, derive_seed, register_method
from methods.grpo import GRPO, GRPOConfig


@dataclass(frozen=True)
class MixGRPOConfig(GRPOConfig):
    sampler: Literal["ddim", "sde"] = "ddim"  # outside the window: DDIM eta = 0 (ODE)
    window_size: int = 4  # w (paper: 4 of 25 steps)
    window_stride: int = 1  # s
    window_tau: int | None = None  # iterations per window position; None: 1/12 of the trial (paper: 25 of 300)
    kl_coef: float = 0.0  # the reference script's kl_coeff
    adv_std: Literal["population", "unbiased"] = "unbiased"  # MixGRPO / DanceGRPO: torch's Tensor.std()
    kl_to: Literal["reference", "old"] = "old"
    init_same_noise: bool = True
    window_schedule: Literal["progressive", "random", "frozen"] = "progressive"
    window_start: int = 0  # for `frozen`
    flash: bool = False
    flash_compress: float = 0.4  # fraction of post-window steps kept (paper: 0.4)


PAPER_TAU_FRACTION = 25 / 300  # the paper's window moves every 25 of its 300 training steps


def window_start(schedule: str, iteration: int, n_steps: int, w: int, stride: int, tau: int, fixed: int,
                 seed: int) -> int:
    """First stochastic sampler step of the window at `iteration`, in [0, n_steps - 1 - w]: the window
    lies within steps 0 .. n_steps - 2 (never the last one)."""
    n_pos = n_steps - w
    if schedule == "progressive":
        return (iteration // tau) * stride % n_pos
    if schedule == "random":
        return int(np.random.default_rng([seed, iteration]).integers(n_pos))
    if schedule == "frozen":
        return min(fixed, n_pos - 1)
    raise ValueError(f"unknown window schedule {schedule!r}; accepted: progressive, random, frozen")


def flash_timesteps(ts: torch.Tensor, end: int, compress: float) -> torch.Tensor:
    """Keep ts[: end + 1] (through the window); replace the remaining steps by about
    compress x as many, evenly spaced DDIM jumps ending at -1."""
    n_post = len(ts) - 1 - end
    if n_post <= 1:
        return ts
    n_new = max(1, int(round(n_post * compress)))
    tail = np.round(np.linspace(int(ts[end]), -1, n_new + 1)).astype(np.int64)[1:]
    return torch.cat([ts[: end + 1], torch.as_tensor(tail)])


@register_method("mix_grpo")
class MixGRPO(GRPO):
    Config = MixGRPOConfig
    transient = (*GRPO.transient, "reference")  # a frozen copy of the pretrained policy, rebuilt in __init__
    eval_sampler = "ode"

    def __init__(self, cfg, ctx):
        super().__init__(cfg, ctx)
        S = len(self.actor.timesteps(self.sampler)) - 1
        if not 1 <= cfg.window_size <= S - 1:
            raise ValueError(f"window_size must be in [1, {S - 1}] (never the last step), got {cfg.window_size}")
        self.window_seed = derive_seed(ctx.suite.name, ctx.task, ctx.seed, "mix-window")
        self.tau = cfg.window_tau or max(1, round(PAPER_TAU_FRACTION * self.planned_iterations()))

    def eval_sampler_config(self):
        """The sampler it fine-tunes outside the window: the deterministic ODE over all steps."""
        return SamplerConfig("ode", self.cfg.sampler_steps, ddim_eps=self.cfg.ddim_eps)

    def sampling_plan(self):
        cfg = self.cfg
        ts = self.actor.timesteps(self.sampler)
        S, w = len(ts) - 1, cfg.window_size
        start = window_start(cfg.window_schedule, self.iteration, S, w, cfg.window_stride, self.tau,
                             cfg.window_start, self.window_seed)
        if cfg.flash:
            ts = flash_timesteps(ts, start + w, cfg.flash_compress)
        mask = np.zeros(len(ts) - 1, bool)
        mask[start:start + w] = True
        return ts, mask
