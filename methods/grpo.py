"""GRPO for diffusion policies (DanceGRPO / Flow-GRPO adapted to episodes).

No critic. Each iteration: n_groups initial states x G episodes with a stochastic sampler; each
episode's score is normalized within its group; the advantage is broadcast to every env step and
every trained denoising step of that episode; PPO clip per step, averaged over trained steps, plus
kl_coef x the closed-form KL to the frozen pretrained denoiser. As Flow-GRPO and DanceGRPO, the last
denoising step (std ~0 before the floor) is never trained.
Our adaptation: an "image" is an episode; chunks of one episode share its advantage.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from bench import GroupPGMethod, SamplerConfig, chain_step_loss, register_method


@dataclass(frozen=True)
class GRPOConfig:
    n_groups: int = 8  # initial states per iteration
    group_size: int = 8  # G episodes per initial state (robot GRPO papers: 8)
    sampler: Literal["ddim", "sde", "ddpm"] = "ddim"  # DDIM eta = 1 by default
    sampler_steps: int | None = None  # None = K
    eta: float = 1.0
    adv_mode: Literal["std", "none", "global_std", "quasi_norm"] = "std"
    adv_std: Literal["population", "unbiased"] = "population"  # group std of adv_mode std (Flow-GRPO: np.std)
    adv_clip: float = 5.0
    score: Literal["auto", "return", "success", "success+return"] = "auto"  # auto: the suite's score rule
    clip: float = 0.01  # matches the mean reduction of log-probs (use ~0.2 with "sum")
    logprob_reduce: Literal["mean", "sum"] = "mean"
    ddim_eps: Literal["from_x0", "raw"] = "from_x0"  # DDIM direction term: noise implied by the clamped x0 (DPPO)
    timestep_fraction: float = 1.0  # random subset of stochastic steps trained per sample (DanceGRPO: 0.6)
    kl_coef: float = 0.01  # KL weight, Flow-GRPO's beta (0.01-0.04); 0 disables it
    kl_to: Literal["reference", "old"] = "reference"  # KL to the frozen pretrained policy, or to the rollout policy
    init_same_noise: bool = False  # group members share each chunk's initial noise x_K
    actor_lr: float = 1e-4
    update_epochs: int = 2
    batch_size: int = 4096  # (env step, denoising step) pairs per minibatch
    max_grad_norm: float | None = 1.0
    min_sampling_std: float = 0.1
    min_logprob_std: float = 0.1


@register_method("grpo")
class GRPO(GroupPGMethod):
    Config = GRPOConfig
    policy_family = "diffusion"
    transient = (*GroupPGMethod.transient, "ts", "mask")  # this iteration's sampling plan, set at its start
    hash_aliases = {"kl_coef": "beta"}  # first published as `beta` (Flow-GRPO's name): trial ids keep it
    def __init__(self, cfg, ctx):
        super().__init__(cfg, ctx)
        self.actor = ctx.policy
        self.reference = self.actor.frozen_copy() if cfg.kl_coef > 0 and cfg.kl_to == "reference" else None
        self.sampler = SamplerConfig(cfg.sampler, cfg.sampler_steps, cfg.eta, cfg.min_sampling_std,
                                     cfg.min_logprob_std, logprob_reduce=cfg.logprob_reduce,
                                     ddim_eps=cfg.ddim_eps)
        self.opt = torch.optim.Adam(self.actor.net.parameters(), lr=cfg.actor_lr)
        self.start_groups()

    # --- what the GRPO variants change -------------------------------------------------------
    def sampling_plan(self) -> tuple[torch.Tensor, np.ndarray]:
        """-> (timesteps (S + 1,), stochastic mask (S,)): here every step is stochastic."""
        ts = self.actor.timesteps(self.sampler)
        return ts, np.ones(len(ts) - 1, bool)

    # --- the sampler, the update items and their loss (the loop is bench.grouppg's) ----------
    def group_policy_fn(self, obs):
        cfg = self.cfg
        x_K = None
        if cfg.init_same_noise:  # one x_K per group, repeated for its G members
            base = torch.randn(len(obs) // cfg.group_size, *self.actor.shape, generator=self.ctx.generator)
            x_K = base.repeat_interleave(cfg.group_size, 0)
        out = self.actor.sample(obs, self.sampler, generator=self.ctx.generator, stochastic_mask=self.mask,
                                timesteps=self.ts, init_noise=x_K)
        return out.actions, {"actions": out.actions, "chain": out.chain, "logprob": out.logprob}

    def train_iteration(self):
        self.ts, self.mask = self.sampling_plan()  # this iteration's steps (MixGRPO moves its window)
        return super().train_iteration()

    def prepare_update(self, batch):
        """(sample, trained step) pairs over samples with non-zero advantage (zero-variance groups carry
        no signal); each sample gets its own random subset of the stochastic steps but the last."""
        cfg = self.cfg
        obs, adv, chain, old_logp = batch.real_steps("chain", "logprob")  # chain (M, S + 1, Ta, Da)
        keep = adv != 0
        obs, chain, old_logp, adv = obs[keep], chain[keep], old_logp[keep], adv[keep]
        steps = np.flatnonzero(self.mask[:-1])  # the last step is never trained
        n_train = max(1, int(round(cfg.timestep_fraction * len(steps))))
        js = torch.zeros(0, n_train, dtype=torch.long)
        if len(obs) and len(steps):
            sub = torch.stack([torch.randperm(len(steps), generator=self.ctx.generator)[:n_train]
                               for _ in range(len(obs))])
            js = torch.as_tensor(steps)[sub]  # (M, n_train)
        return (obs, adv, chain, old_logp, js), js.numel(), {"trained_steps": float(n_train)}

    def item_loss(self, data, p):
        cfg = self.cfg
        obs, adv, chain, old_logp, js = data
        e, j = p // js.shape[1], js.flatten()[p]
        return chain_step_loss(self.actor, self.sampler, obs[e], chain[e, j], chain[e, j + 1], j, old_logp[e, j],
                               adv[e], cfg.clip, self.ts, self.reference, cfg.kl_coef, cfg.kl_to)
