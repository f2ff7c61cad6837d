"""Group rollouts for critic-free methods (GRPO family, DLPO): n_groups initial states x G episodes,
the G envs of a group reset to one identical state through the suite's `reset(state_ids)` contract."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bench.advantage import group_advantages
from bench.rollout import EpisodeBatch, PolicyFn, collect_episodes


@dataclass
class GroupBatch:
    episodes: EpisodeBatch  # (T, N = n_groups * G) padded chunk steps, mask marks real ones
    scores: np.ndarray  # (n_active, G) episode scores of the groups that ran (all but at a budget's end)
    advantages: np.ndarray  # (n_groups, G), 0 for groups that did not run
    degenerate: np.ndarray  # (n_groups,) bool: zero-variance groups (no signal, advantages 0)
    diversity: float  # mean over groups of the mean pairwise L2 distance of first action chunks

    @property
    def step_advantages(self) -> torch.Tensor:
        """(T, N): each episode's advantage broadcast to its env steps (0 on padding)."""
        adv = torch.as_tensor(self.advantages.reshape(-1), dtype=torch.float32)
        return adv[None].expand_as(self.episodes.mask) * self.episodes.mask

    def real_steps(self, *keys: str) -> tuple[torch.Tensor, ...]:
        """(obs (M, obs_dim), advantages (M,), *extras[key] (M, ...)) over the M real (env step,
        episode) samples, padding dropped."""
        m = self.episodes.mask.flatten()
        return (self.episodes.obs.flatten(0, 1)[m], self.step_advantages.flatten()[m],
                *(self.episodes.extras[k].flatten(0, 1)[m] for k in keys))

    def metrics(self) -> dict[str, float]:
        return {"score_mean": float(self.scores.mean()), "degenerate_groups": float(self.degenerate.sum()),
                "diversity": self.diversity}


def episode_scores(returns: np.ndarray, successes: np.ndarray, rule: str) -> np.ndarray:
    """Per-episode score: 'return', 'success', or 'success+return' (success, ties broken by a small
    multiple of the return)."""
    if rule == "return":
        return returns.astype(np.float64)
    if rule == "success":
        return successes.astype(np.float64)
    if rule == "success+return":
        return successes.astype(np.float64) + 1e-3 * returns
    raise ValueError(f"unknown score rule {rule!r}; accepted: return, success, success+return")


def first_chunk_diversity(first_chunks: torch.Tensor, group_size: int) -> float:
    """first_chunks (N, Ta, Da) -> mean over groups of the mean pairwise L2 distance within the group."""
    x = first_chunks.reshape(-1, group_size, first_chunks[0].numel()).double()
    d = torch.cdist(x, x)  # (n_groups, G, G)
    G = group_size
    return float(d.sum((1, 2)).mean() / (G * (G - 1))) if G > 1 else 0.0


def group_rollout(ctx, policy_fn: PolicyFn, n_groups: int, group_size: int, iteration: int, score_rule: str,
                  adv_mode: str = "std", adv_clip: float = 5.0, quasi_p: float = 0.8, ddof: int = 0) -> GroupBatch:
    """One episode per env; env i of group g starts from the group's state. policy_fn must put the
    sampled chunks under extras['actions'] (used for the diversity metric)."""
    if ctx.env.num_envs != n_groups * group_size:
        raise ValueError(f"env has {ctx.env.num_envs} sub-envs, expected n_groups x group_size = "
                         f"{n_groups * group_size}")
    ids = ctx.next_group_states(n_groups, group_size, iteration)
    n_active, max_chunk_steps = budget_plan(ctx.steps_left(), n_groups, group_size, ctx.policy_spec.max_episode_steps,
                                            ctx.policy_spec.act_steps)
    active = np.arange(n_groups * group_size) < n_active * group_size
    eps = collect_episodes(ctx.env, ctx.normalizer, policy_fn, ids, ctx.counters, active=active,
                           max_chunk_steps=max_chunk_steps, skip_ended=True)
    rule = score_rule if score_rule != "auto" else ctx.policy_spec.score
    scores = episode_scores(eps.returns, eps.successes, rule).reshape(n_groups, group_size)[:n_active]
    adv, degenerate = group_advantages(scores, adv_mode, quasi_p, adv_clip, ddof=ddof)
    pad = n_groups - n_active  # groups the budget left out: no episodes, no signal
    adv = np.concatenate([adv, np.zeros((pad, group_size))])
    degenerate = np.concatenate([degenerate, np.ones(pad, bool)])
    div = first_chunk_diversity(eps.extras["actions"][0][: n_active * group_size], group_size)
    return GroupBatch(eps, scores, adv, degenerate, div)


def budget_plan(steps_left: int, n_groups: int, group_size: int, episode_steps: int,
                act_steps: int) -> tuple[int, int | None]:
    """-> (groups to run, chunk-step cap per episode or None) so that a group rollout ends within one
    vector step of the budget: all groups when their longest possible episodes fit in steps_left;
    else as many whole groups as fit; else one group with episodes cut after
    ceil(steps_left / (G x act_steps)) chunk steps."""
    if steps_left >= n_groups * group_size * episode_steps:
        return n_groups, None
    if steps_left >= group_size * episode_steps:
        return steps_left // (group_size * episode_steps), None
    return 1, max(1, -(-steps_left // (group_size * act_steps)))
