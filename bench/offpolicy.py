"""The off-policy template: continuing rollouts into a replay buffer of chunk transitions, then many
gradient updates on replayed batches. SAC, DSRL (both variants), QSM and RSM are this loop; each method
file holds only what it stores, how it acts and its update. One iteration (`train_iteration`):

    batch = collect n_steps chunk steps from n_envs envs                         (T, N, ...)
            with `warmup_step` until learning_starts transitions were added, then `explore_step`
    replay <- (obs, stored action, summed chunk reward, next obs, terminated) for each of T * N rows
    once warm-up is over: owed += utd * transitions added; run floor(owed) times
        stats = update(replay.sample(batch_size))      one gradient step of every network it trains
    stats += after_updates(number of updates run)      e.g. DSRL's noise-critic distillation
    metrics: the updates' mean stats, train_return / train_success of episodes that ended, the replay
    size, and the policy's forward passes per sample in the rollout and in the updates

Time limits are not terminals: a truncated transition's target bootstraps from its next observation
(the harness's protocol for every method; a method whose definition says otherwise documents it).

A transition is one chunk step of one env (act_steps env steps): the unit of the replay buffer, of
`learning_starts` and of `utd`, as in the references (DSRL's chunk wrapper, SB3 on it). Updates per env
step are utd / act_steps.

Config fields the template reads: n_envs, n_steps, utd (gradient updates per transition), batch_size,
buffer_size and learning_starts (transitions), reward_scale. A subclass builds its networks
and optimizers in __init__, then calls `self.start_replay(stored_shape)`; it implements `explore_step`,
`warmup_step` (default: explore_step) and `update`.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from typing import ClassVar

import numpy as np
import torch

from bench.method import Method
from bench.replay import ReplayBatch, ReplayBuffer
from bench.updates import mean_stats


class OffPolicyMethod(Method):
    """A Method whose iteration is the off-policy loop above."""

    # the budget's rollout size (n_envs, n_steps) would change how often updates run: the references'
    # schedule (n_envs, n_steps, utd) is part of the algorithm, so a budget sets only its env steps
    rollout_fields: ClassVar[tuple[str, ...]] = ()

    def start_replay(self, stored_shape: tuple[int, ...]) -> None:
        """The replay buffer (rows of `stored_shape` actions), the collector, the update counters."""
        self.replay = ReplayBuffer(self.cfg.buffer_size, self.ctx.policy_spec.obs_dim, stored_shape)
        self.collector = self.ctx.step_collector()
        self.updates_owed = 0.0  # fractional updates carried to the next iteration
        self.updates = 0  # gradient updates run

    @abstractmethod
    def explore_step(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (N, obs_dim) -> (executed chunks (N, Ta, Da) in [-1, 1], what the buffer stores for them
        (N, *stored_shape)). Runs without gradients."""

    def warmup_step(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The same as explore_step, for the first learning_starts transitions (the pretrained policy, or
        uniform actions from scratch)."""
        return self.explore_step(obs)

    @abstractmethod
    def update(self, batch: ReplayBatch) -> dict[str, float]:
        """One gradient update on a replayed batch (rewards already multiplied by reward_scale) -> stats."""

    def after_updates(self, n: int) -> dict[str, float]:
        """Called after an iteration's n >= 1 updates -> extra stats (DSRL distils its noise critic here)."""
        return {}

    def warming_up(self) -> bool:
        """Whether the next iteration still collects with the warm-up policy and runs no update."""
        return self.replay.added < self.cfg.learning_starts

    def policy_nfe(self) -> int:
        return self.ctx.policy.nfe

    def train_iteration(self) -> dict[str, float]:
        cfg, counters = self.cfg, self.ctx.counters
        warm = self.warming_up()
        nfe0 = self.policy_nfe()
        step = self.warmup_step if warm else self.explore_step
        batch = self.collector.collect(lambda o: _as_extras(step(o)), cfg.n_steps)
        nfe_rollout = self.policy_nfe() - nfe0
        T, N = batch.rewards.shape
        self.replay.add(batch.obs.flatten(0, 1), batch.extras["stored"].flatten(0, 1), batch.rewards.flatten(),
                        batch.final_obs.flatten(0, 1), batch.terminated.flatten())
        stats: list[dict[str, float]] = []
        if self.replay.added >= cfg.learning_starts:
            self.updates_owed += cfg.utd * T * N
            n = math.floor(self.updates_owed)
            self.updates_owed -= n
            for _ in range(n):
                b = self.replay.sample(cfg.batch_size, self.ctx.generator)
                if cfg.reward_scale != 1.0:
                    b.reward = b.reward * cfg.reward_scale
                stats.append(self.update(b))
                counters.grad_steps += 1
                self.updates += 1
            extra = self.after_updates(n) if n else {}
        else:
            extra = {}
        out = {**mean_stats(stats), **extra, "replay_size": float(len(self.replay)), "warmup": float(warm),
               "nfe_rollout": float(nfe_rollout), "nfe_update": float(self.policy_nfe() - nfe0 - nfe_rollout)}
        if batch.episode_returns:
            out.update(train_return=float(np.mean(batch.episode_returns)),
                       train_success=float(np.mean(batch.episode_successes)))
        return out


def _as_extras(out: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    chunks, stored = out
    return chunks, {"stored": stored}


def td_target(reward: torch.Tensor, terminated: torch.Tensor, gamma: float, next_q: torch.Tensor) -> torch.Tensor:
    """y = r + gamma (1 - terminated) Q'(s', a'): reward, terminated, next_q (B,) -> (B,)."""
    return reward + gamma * (1.0 - terminated) * next_q


def ensemble_mse(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """SB3's critic loss 0.5 * sum_i MSE(Q_i, y): q (n, B), target (B,) or (n, B) -> scalar."""
    return 0.5 * ((q - target) ** 2).mean(-1).sum()


def descend(loss: torch.Tensor, optimizer: torch.optim.Optimizer) -> float:
    """zero_grad -> backward -> step of one optimizer (the off-policy updates step each network on its
    own loss; counting gradient steps is the template's) -> the loss's value."""
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return loss.item()
