"""Neighbor GRPO (He et al. 2025): deterministic ODE rollouts; exploration only by perturbing the
initial noise of each group member around a shared base noise; a softmax-distance surrogate policy
over the group's candidates replaces per-step Gaussian likelihoods.

At a trained denoising step j, anchor b's model prediction x_hat = ODE_step_theta(x_j^(b)) defines
pi_theta(i) = softmax_i(-d(x_{j+1}^(i), x_hat) / tau) over the group's candidates i (recorded latents,
constants). PPO clip of pi_theta / pi_old weighted by the candidates' quasi-norm advantages.
Our adaptation to action chunks: the base noise is shared per (group, env-step index); after the
first env step the group members see different observations, so candidates come from nearby but not
identical states, and each anchor's prediction is conditioned on the anchor's own observation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from bench import GroupPGMethod, SamplerConfig, register_method


@dataclass(frozen=True)
class NeighborGRPOConfig:
    n_groups: int = 8
    group_size: int = 8  # G (paper: 12)
    sampler_steps: int | None = None  # ODE (DDIM eta = 0) steps; None = K
    sigma: float = 0.3  # x_K^(i) = sqrt(1 - sigma^2) x_K* + sigma delta^(i)
    n_anchors: int = 4  # B anchors per group (paper: 4 of 12)
    temperature: float = 0.1  # tau of the softmax over negative distances
    distance_reduce: Literal["mean", "sum"] = "mean"  # over chunk elements
    adv_mode: Literal["std", "none", "global_std", "quasi_norm"] = "quasi_norm"
    quasi_p: float = 0.8
    adv_clip: float = 5.0
    score: Literal["auto", "return", "success", "success+return"] = "auto"
    clip: float = 0.2  # reported
    timestep_fraction: float = 0.2  # denoising steps trained per anchor, as a fraction of S
    actor_lr: float = 1e-4
    update_epochs: int = 2
    batch_size: int = 1024  # (anchor, step) items per minibatch
    max_grad_norm: float | None = 1.0
    ddim_eps: Literal["from_x0", "raw"] = "from_x0"  # ODE step direction term: noise implied by the clamped x0 (DPPO)
    # which env steps' chunks are trained: "all", or "first" (the one chunk where every group member still
    # sees the same observation, the paper's one-prompt-per-group setting)
    train_env_steps: Literal["all", "first"] = "all"


def perturbed_noise(base: torch.Tensor, group_size: int, sigma: float, generator=None) -> torch.Tensor:
    """base (n_groups, ...) ~ N(0, I) -> (n_groups * G, ...) candidates sqrt(1 - s^2) base + s delta,
    again N(0, I) marginally."""
    rep = base.repeat_interleave(group_size, 0)
    return (1 - sigma**2) ** 0.5 * rep + sigma * torch.randn(rep.shape, generator=generator)


def candidate_logits(pred, cands, alive, temperature: float, reduce: str):
    """pred (I, Ta, Da), cands (I, G, Ta, Da), alive (I, G) -> masked log-softmax over G: (I, G)."""
    d = (cands - pred[:, None]) ** 2
    d = d.flatten(2).mean(-1) if reduce == "mean" else d.flatten(2).sum(-1)
    return torch.log_softmax((-d / temperature).masked_fill(~alive, -1e9), dim=-1)  # finite: no NaN grads


@register_method("neighbor_grpo")
class NeighborGRPO(GroupPGMethod):
    Config = NeighborGRPOConfig
    eval_sampler = "ode"
    policy_family = "diffusion"
    later_defaults = {"train_env_steps": "all"}  # added after the first leaderboard trials

    def __init__(self, cfg, ctx):
        super().__init__(cfg, ctx)
        self.actor = ctx.policy
        self.sampler = SamplerConfig("ode", cfg.sampler_steps, ddim_eps=cfg.ddim_eps)
        self.ts = self.actor.timesteps(self.sampler)
        self.opt = torch.optim.Adam(self.actor.net.parameters(), lr=cfg.actor_lr)
        self.start_groups()

    def eval_sampler_config(self):
        """The sampler it fine-tunes: the deterministic ODE (not the harness's DDPM)."""
        return self.sampler

    def group_policy_fn(self, obs):
        base = torch.randn(self.cfg.n_groups, *self.actor.shape, generator=self.ctx.generator)
        x_K = perturbed_noise(base, self.cfg.group_size, self.cfg.sigma, self.ctx.generator)
        out = self.actor.sample(obs, self.sampler, generator=self.ctx.generator, init_noise=x_K,
                                record_logprob=False)
        return out.actions, {"actions": out.actions, "chain": out.chain}

    def _items(self, alive_tg: torch.Tensor) -> torch.Tensor:
        """alive_tg (T, n_groups, G) -> items (I, 4) of (t, g, anchor b, step j)."""
        cfg, gen = self.cfg, self.ctx.generator
        S = len(self.ts) - 1
        n_train = max(1, int(round(cfg.timestep_fraction * S)))
        if cfg.train_env_steps == "first":
            alive_tg = alive_tg[:1]
        rows = []
        for t, g in torch.nonzero(alive_tg.sum(-1) >= 2).tolist():
            members = torch.nonzero(alive_tg[t, g]).flatten()
            anchors = members[torch.randperm(len(members), generator=gen)[: cfg.n_anchors]]
            for b in anchors.tolist():
                for j in torch.randperm(S, generator=gen)[:n_train].tolist():
                    rows.append((t, g, b, j))
        return torch.as_tensor(rows, dtype=torch.long).view(-1, 4)

    def _logits(self, items, obs, chain, alive):
        t, g, b, j = items.unbind(1)
        x = chain[t, g, b, j]
        mean, _ = self.actor.step_dist(x, self.ts[j], self.ts[j + 1], obs[t, g, b], self.sampler, True)
        return candidate_logits(mean, chain[t, g, :, j + 1], alive[t, g], self.cfg.temperature,
                                self.cfg.distance_reduce)

    def prepare_update(self, batch):
        """Items (t, g, anchor b, step j) of live groups, with the softmax log-probs under the rollout
        weights."""
        cfg = self.cfg
        ep = batch.episodes
        T, G = ep.mask.shape[0], cfg.group_size
        obs = ep.obs.view(T, cfg.n_groups, G, -1)
        chain = ep.extras["chain"].view(T, cfg.n_groups, G, *ep.extras["chain"].shape[2:])
        alive = ep.mask.view(T, cfg.n_groups, G)
        adv = torch.as_tensor(batch.advantages, dtype=torch.float32)  # (n_groups, G)
        live_groups = torch.as_tensor(~batch.degenerate)
        items = self._items(alive & live_groups[None, :, None])
        old = None
        if len(items):
            with torch.no_grad():
                old = self._logits(items, obs, chain, alive)
        return (items, obs, chain, alive, adv, old), len(items), {"items": float(len(items))}

    def item_loss(self, data, p):
        cfg = self.cfg
        items, obs, chain, alive, adv, old = data
        it, valid = items[p], alive[items[p, 0], items[p, 1]]
        new = self._logits(it, obs, chain, alive)
        # clamp before exp: softmax log-probs can move by tens, and the clip caps the gain anyway
        log_ratio = torch.where(valid, new - old[p], torch.zeros_like(new)).clamp(-10, 10)
        ratio, a = log_ratio.exp(), adv[it[:, 1]]
        surr = torch.min(ratio * a, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * a)
        loss = -(surr * valid).sum() / valid.sum()
        with torch.no_grad():
            kl = (((ratio - 1) - log_ratio) * valid).sum() / valid.sum()
            cf = (((ratio - 1).abs() > cfg.clip) & valid).sum() / valid.sum()
        return loss, {"pg_loss": loss.item(), "approx_kl": kl.item(), "clipfrac": cf.item()}
