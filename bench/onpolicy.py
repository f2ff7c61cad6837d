"""The on-policy template: continuing rollouts -> GAE with a critic -> minibatched PPO-style updates.

Gaussian PPO, DPPO, NCDPO, ReinFlow and FPO are this loop; each method file holds only its sampler and
its policy loss. One iteration (`train_iteration`):

    batch = collect n_steps chunk steps from n_envs envs with `rollout_step`     (T, N, ...)
    adv, ret = GAE(batch, critic, gamma, gae_lambda, reward scaler)              (T, N) each
    flatten to M = T * N env steps; then for each index tensor of `minibatch_indices(M)`:
        stats = update_minibatch(...)   critic-only while iteration < critic_warmup_iters
        stop when stats["approx_kl"] > cfg.target_kl (if the config has one)
    metrics: the minibatches' mean stats, train_return / train_success of episodes that ended, and the
    policy's forward passes per sample in the rollout and in the update (nfe_rollout, nfe_update)

Config fields the template reads: n_steps, gamma, gae_lambda, vf_coef, critic_warmup_iters, max_grad_norm,
target_kl (optional), update_epochs, batch_size, drop_partial_minibatch (optional: skip an epoch's partial
last minibatch; default False). A subclass sets in __init__ (in the order that fixes its
parameter initialisation): self.actor, self.critic, self.scaler (or None), and calls
`self.start_rollouts()`; it implements `rollout_step`, `policy_loss` and `optimizers`.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from bench.method import Method
from bench.updates import gae_targets, mean_stats, minibatches, optimizer_step

NO_POLICY_STATS = {"pg_loss": 0.0, "approx_kl": 0.0, "clipfrac": 0.0}  # critic warm-up minibatches


class OnPolicyMethod(Method):
    """A Method whose iteration is the on-policy loop above."""

    def start_rollouts(self) -> None:
        """The continuing-rollout collector over the trial's training env and the iteration counter."""
        self.collector = self.ctx.step_collector()
        self.iteration = 0

    @abstractmethod
    def rollout_step(self, obs: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """obs (N, obs_dim) -> (executed chunks (N, Ta, Da) in [-1, 1], extras {name: (N, ...)}: what
        `policy_loss` needs, e.g. the rollout's log-probs). Runs without gradients."""

    def policy_loss(self, obs: torch.Tensor, extras: dict[str, torch.Tensor], adv: torch.Tensor,
                    idx: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """The policy's loss on minibatch `idx` of the flattened batch (obs (M, obs_dim), extras (M, ...),
        raw advantages (M,)) -> (scalar loss, stats with at least pg_loss, approx_kl, clipfrac). Every
        method implements it, unless it overrides `update_minibatch` for another backward pass (NCDPO
        backpropagates in micro-batches)."""
        raise NotImplementedError(f"{type(self).__name__} implements neither policy_loss nor update_minibatch")

    @abstractmethod
    def optimizers(self, warmup: bool) -> list[torch.optim.Optimizer]:
        """The optimizers one minibatch steps, in order (the critic's only, during warm-up)."""

    def clip_params(self) -> list[torch.nn.Parameter] | Any:
        """The parameters cfg.max_grad_norm clips (default: the actor's network)."""
        return self.actor.net.parameters()

    def minibatch_indices(self, n: int) -> Iterator[torch.Tensor]:
        """Index tensors over the n flattened env steps: update_epochs random permutations cut into
        batch_size pieces (methods with another sample space, e.g. DPPO's (env step, denoising step)
        pairs, override this and interpret idx in their losses)."""
        return minibatches(n, self.cfg.batch_size, self.cfg.update_epochs, self.ctx.generator,
                           getattr(self.cfg, "drop_partial_minibatch", False))

    def value_loss(self, obs: torch.Tensor, ret: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """0.5 * mean (V(obs[idx]) - ret[idx])^2."""
        return 0.5 * ((self.critic(obs[idx]) - ret[idx]) ** 2).mean()

    def update_minibatch(self, obs, extras, adv, ret, idx, warmup: bool) -> dict[str, float]:
        """One optimizer step on minibatch idx: loss = policy loss + vf_coef * value loss (value loss only
        in warm-up); -> stats with v_loss."""
        cfg = self.cfg
        v_loss = self.value_loss(obs, ret, idx)
        if warmup:
            loss, st = cfg.vf_coef * v_loss, dict(NO_POLICY_STATS)
        else:
            pg, st = self.policy_loss(obs, extras, adv, idx)
            loss = pg + cfg.vf_coef * v_loss
        optimizer_step(loss, self.optimizers(warmup), self.ctx.counters, self.clip_params(), cfg.max_grad_norm)
        return {**st, "v_loss": v_loss.item()}

    def end_iteration(self) -> dict[str, float]:
        """Called after the update: adjust per-iteration schedules (ReinFlow's noise bound); -> extra
        metrics (e.g. the current std)."""
        return {}

    def train_iteration(self) -> dict[str, float]:
        cfg = self.cfg
        nfe0 = self.actor.nfe
        batch = self.collector.collect(self.rollout_step, cfg.n_steps)
        nfe_rollout = self.actor.nfe - nfe0
        adv, ret, _ = gae_targets(batch, self.critic, cfg.gamma, cfg.gae_lambda, self.scaler)
        obs = batch.obs.flatten(0, 1)  # (M, obs_dim), M = T * N env steps
        extras = {k: v.flatten(0, 1) for k, v in batch.extras.items()}
        adv, ret = adv.flatten(), ret.flatten()
        warmup = self.iteration < cfg.critic_warmup_iters
        self.iteration += 1

        target_kl = getattr(cfg, "target_kl", None)
        stats = []
        for idx in self.minibatch_indices(len(obs)):
            stats.append(self.update_minibatch(obs, extras, adv, ret, idx, warmup))
            if target_kl is not None and stats[-1]["approx_kl"] > target_kl:
                break
        out = {**mean_stats(stats), **self.end_iteration(), "nfe_rollout": float(nfe_rollout),
               "nfe_update": float(self.actor.nfe - nfe0 - nfe_rollout)}  # network passes per sample
        if batch.episode_returns:  # training episodes that ended in this batch (exploration noise included)
            out.update(train_return=float(np.mean(batch.episode_returns)),
                       train_success=float(np.mean(batch.episode_successes)))
        return out
