"""The group policy-gradient template: group rollouts -> group-relative advantages -> a minibatched loop
over update items. GRPO, MixGRPO, Neighbor GRPO and DLPO are this loop; each method file holds its
sampler, which items it trains on and their loss. One iteration (`train_iteration`):

    batch = n_groups initial states x G episodes of `group_policy_fn`, scored and normalized per
            group (bench.groups.group_rollout; zero-variance groups are degenerate, advantage 0)
    `adjust_advantages(batch)` (DLPO's batch normalization), iteration += 1
    data, n_items, metrics = `prepare_update(batch)`  (e.g. (sample, denoising step) pairs with
            non-zero advantage; any random draws it needs come before the minibatches)
    for each minibatch p of range(n_items) (update_epochs permutations, batch_size each):
        loss, stats = `item_loss(data, p)`; one optimizer step (grad-norm clip of the actor)
    metrics: group metrics, the minibatches' mean stats, `metrics`, NFE of rollout and update

Config fields the template reads: n_groups, group_size, score, adv_mode, adv_clip, batch_size,
update_epochs, max_grad_norm (and quasi_p, adv_std = "population" | "unbiased" if the config has them).
When no update item exists (every group degenerate), `empty_update_loss()` may still give its steps
(DLPO's demonstration term). A subclass sets self.actor and self.opt
and calls `self.start_groups()`.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Any

import torch

from bench.groups import GroupBatch, group_rollout
from bench.method import GroupMethod
from bench.updates import mean_stats, minibatches, optimizer_step


class GroupPGMethod(GroupMethod):
    """A GroupMethod whose iteration is the loop above."""

    def start_groups(self) -> None:
        self.iteration = 0

    @abstractmethod
    def group_policy_fn(self, obs: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """obs (N = n_groups * G, obs_dim), G consecutive envs per group -> (chunks (N, Ta, Da), extras
        (N, ...)): one chunk step of every live episode."""

    @abstractmethod
    def prepare_update(self, batch: GroupBatch) -> tuple[Any, int, dict[str, float]]:
        """-> (data the loss reads, number of update items, extra metrics)."""

    @abstractmethod
    def item_loss(self, data: Any, p: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """Loss of the update items p (B,) -> (scalar loss, stats with pg_loss, approx_kl, clipfrac)."""

    def empty_update_loss(self) -> tuple[torch.Tensor, dict[str, float]] | None:
        """The loss of one optimizer step in an iteration without update items (every group degenerate),
        taken once per update epoch; None (default): no step."""
        return None

    def adjust_advantages(self, batch: GroupBatch) -> None:
        """Change batch.advantages in place before the update (default: keep the group-relative ones)."""

    def advantage_mode(self) -> str:
        return self.cfg.adv_mode

    def train_iteration(self) -> dict[str, float]:
        cfg = self.cfg
        nfe0 = self.actor.nfe
        extra_args = (cfg.quasi_p,) if hasattr(cfg, "quasi_p") else ()  # else group_rollout's default p
        ddof = 1 if getattr(cfg, "adv_std", "population") == "unbiased" else 0
        batch = group_rollout(self.ctx, self.group_policy_fn, cfg.n_groups, cfg.group_size, self.iteration, cfg.score,
                              self.advantage_mode(), cfg.adv_clip, *extra_args, ddof=ddof)
        self.adjust_advantages(batch)
        nfe_rollout = self.actor.nfe - nfe0
        self.iteration += 1

        data, n_items, extra = self.prepare_update(batch)
        stats = []
        if n_items:
            for p in minibatches(n_items, cfg.batch_size, cfg.update_epochs, self.ctx.generator):
                loss, st = self.item_loss(data, p)
                optimizer_step(loss, [self.opt], self.ctx.counters, self.actor.net.parameters(), cfg.max_grad_norm)
                stats.append(st)
        else:
            for _ in range(cfg.update_epochs):
                step = self.empty_update_loss()
                if step is None:
                    break
                optimizer_step(step[0], [self.opt], self.ctx.counters, self.actor.net.parameters(), cfg.max_grad_norm)
                stats.append(step[1])
        return {**batch.metrics(), **mean_stats(stats), **extra, "nfe_rollout": float(nfe_rollout),
                "nfe_update": float(self.actor.nfe - nfe0 - nfe_rollout)}
