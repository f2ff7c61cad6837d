"""Collection: continuing step rollouts (PPO-style), whole episodes from given states (groups,
evaluation). Policies see normalized observations and emit normalized action chunks; these helpers
convert at the env boundary and keep the trial's counters."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
import torch

from bench.data import Normalizer
from bench.suite import ChunkVecEnv
from bench.timing import phase

# policy_fn(obs (N, obs_dim) normalized) -> (action chunks (N, Ta, Da) normalized, extras {name: (N, ...)})
PolicyFn = Callable[[torch.Tensor], tuple[torch.Tensor, dict[str, torch.Tensor]]]


@dataclass
class Counters:
    env_steps: int = 0
    grad_steps: int = 0
    episodes: int = 0


@dataclass
class StepBatch:
    """T chunk steps from N envs. Observations normalized."""

    obs: torch.Tensor  # (T, N, obs_dim)
    rewards: torch.Tensor  # (T, N)
    terminated: torch.Tensor  # (T, N) bool
    truncated: torch.Tensor  # (T, N) bool
    final_obs: torch.Tensor  # (T, N, obs_dim): observation after the chunk, before any reset
    next_obs: torch.Tensor  # (N, obs_dim) observation after the last step
    extras: dict[str, torch.Tensor]  # (T, N, ...)
    episode_returns: list[float] = field(default_factory=list)  # episodes that ended in this batch
    episode_successes: list[bool] = field(default_factory=list)


def _act(env: ChunkVecEnv, normalizer: Normalizer, chunks: torch.Tensor, active: np.ndarray | None = None):
    """Execute chunks (N, Ta, Da); `active` (N,) bool: only those envs step (None, or an env without
    `partial_steps`: all of them)."""
    a = normalizer.unact(chunks[:, : env.spec.act_steps]).double().numpy()
    with phase("env"):
        if active is None or not env.partial_steps:
            return env.step_chunk(a)
        return env.step_chunk(a, active)


def _sample(policy_fn: PolicyFn, obs: torch.Tensor):
    with phase("sample"):
        return policy_fn(obs)


def ordinary_tensors(batch):
    """A batch dataclass with every tensor (also inside dicts) cloned out of inference mode: inference
    tensors cannot be saved for backward ("Inference tensors cannot be saved for backward")."""
    def conv(v):
        if isinstance(v, torch.Tensor):
            return v.clone() if v.is_inference() else v
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v

    return replace(batch, **{f.name: conv(getattr(batch, f.name)) for f in fields(batch)})


class StepCollector:
    """Continuing rollouts over one vector env: episodes carry over between iterations."""

    def __init__(self, env: ChunkVecEnv, normalizer: Normalizer, counters: Counters,
                 steps_left: Callable[[], int] | None = None):
        """steps_left() -> env steps left in the trial's budget: a collection never runs more chunk steps
        than it takes to reach it (the last iteration of a trial is shortened)."""
        self.env, self.normalizer, self.counters, self.steps_left = env, normalizer, counters, steps_left
        self.restart()

    def restart(self) -> None:
        """Start fresh episodes in every env (at trial segment boundaries; see TrialContext)."""
        self.obs = self._norm(self.env.reset())
        self._ret = np.zeros(self.env.num_envs)
        self._succ = np.zeros(self.env.num_envs, bool)

    def get_state(self) -> dict[str, Any]:
        """The running episodes' decision-point observation and return / success so far."""
        return {"obs": self.obs.clone(), "ret": self._ret.copy(), "succ": self._succ.copy()}

    def set_state(self, state: dict[str, Any]) -> None:
        self.obs = torch.as_tensor(state["obs"]).clone()
        self._ret, self._succ = np.array(state["ret"], dtype=np.float64), np.array(state["succ"], dtype=bool)

    def _norm(self, obs: np.ndarray) -> torch.Tensor:
        return self.normalizer.obs(torch.as_tensor(obs, dtype=torch.float32))

    def capped_steps(self, n_steps: int) -> int:
        """n_steps, or fewer chunk steps where the budget ends sooner (at least one)."""
        if self.steps_left is None:
            return n_steps
        per_step = self.env.num_envs * self.env.spec.act_steps
        return max(1, min(n_steps, -(-self.steps_left() // per_step)))

    def collect(self, policy_fn: PolicyFn, n_steps: int) -> StepBatch:
        """n_steps chunk steps of every env (fewer at the end of the budget, see capped_steps). Sampled
        under inference mode; the batch holds ordinary tensors, so losses may be built on any of them."""
        return ordinary_tensors(self._collect(policy_fn, n_steps))

    @torch.inference_mode()
    def _collect(self, policy_fn: PolicyFn, n_steps: int) -> StepBatch:
        n_steps = self.capped_steps(n_steps)
        obs_l, rew, term, trunc, fin, extras_l = [], [], [], [], [], []
        returns, successes = [], []
        for _ in range(n_steps):
            chunks, extras = _sample(policy_fn, self.obs)
            res = _act(self.env, self.normalizer, chunks)
            self.counters.env_steps += int(res.steps.sum())
            self._ret += res.reward
            self._succ |= res.success
            ended = res.terminated | res.truncated
            for i in np.flatnonzero(ended):
                returns.append(float(self._ret[i]))
                successes.append(bool(self._succ[i]))
            self._ret[ended], self._succ[ended] = 0.0, False
            obs_l.append(self.obs)
            rew.append(res.reward)
            term.append(res.terminated)
            trunc.append(res.truncated)
            fin.append(self._norm(res.final_obs))
            extras_l.append(extras)
            # final_obs equals obs unless an episode ended and was reset: then normalize only once
            self.obs = fin[-1] if np.array_equal(res.obs, res.final_obs) else self._norm(res.obs)
        self.counters.episodes += len(returns)
        return StepBatch(
            torch.stack(obs_l), torch.as_tensor(np.stack(rew), dtype=torch.float32),
            torch.as_tensor(np.stack(term)), torch.as_tensor(np.stack(trunc)), torch.stack(fin), self.obs,
            {k: torch.stack([e[k] for e in extras_l]) for k in extras_l[0]}, returns, successes,
        )


@dataclass
class EpisodeBatch:
    """One episode per env from given initial states, padded to T chunk steps."""

    obs: torch.Tensor  # (T, N, obs_dim) normalized
    mask: torch.Tensor  # (T, N) bool: step t belongs to the episode
    rewards: torch.Tensor  # (T, N)
    extras: dict[str, torch.Tensor]  # (T, N, ...)
    returns: np.ndarray  # (N,)
    successes: np.ndarray  # (N,) bool
    lengths: np.ndarray  # (N,) chunk steps
    env_steps: np.ndarray  # (N,) env steps of each episode


def collect_episodes(env: ChunkVecEnv, normalizer: Normalizer, policy_fn: PolicyFn, state_ids: np.ndarray,
                     counters: Counters | None = None, keep: bool = True, active: np.ndarray | None = None,
                     max_chunk_steps: int | None = None, end_on_success: bool = False,
                     skip_ended: bool = False) -> EpisodeBatch:
    """Run exactly one episode in every env, env i starting from state_ids[i]. Envs whose episode
    ended keep stepping (autoreset) but their steps are masked out and not counted, unless skip_ended.
    Sampled under inference mode; the batch holds ordinary tensors.

    active (N,) bool: envs outside it run no episode (all masked, nothing counted); max_chunk_steps:
    episodes are cut after that many chunk steps (the end of a trial's budget); end_on_success: an
    episode ends at the chunk of its first success (Meta-World's evaluator's terminate-on-success);
    skip_ended: envs whose episode ended are not simulated further where the env allows it (the policy
    still sees every env, so its noise draws and the live envs' results are the same either way; the
    autoreset in the chunk where an episode ends still happens, the later ones do not)."""
    return ordinary_tensors(_collect_episodes(env, normalizer, policy_fn, state_ids, counters, keep, active,
                                              max_chunk_steps, end_on_success, skip_ended))


@torch.inference_mode()
def _collect_episodes(env, normalizer, policy_fn, state_ids, counters, keep, active, max_chunk_steps,
                      end_on_success, skip_ended=False) -> EpisodeBatch:
    n = env.num_envs
    obs = normalizer.obs(torch.as_tensor(env.reset(state_ids), dtype=torch.float32))
    alive = np.ones(n, bool) if active is None else np.asarray(active, bool).copy()
    n_episodes = int(alive.sum())
    returns, successes, lengths = np.zeros(n), np.zeros(n, bool), np.zeros(n, np.int64)
    env_steps = np.zeros(n, np.int64)
    obs_l, mask_l, rew_l, extras_l = [], [], [], []
    t = 0
    while alive.any() and (max_chunk_steps is None or t < max_chunk_steps):
        t += 1
        chunks, extras = _sample(policy_fn, obs)
        res = _act(env, normalizer, chunks, alive.copy() if skip_ended else None)
        if counters is not None:
            counters.env_steps += int(res.steps[alive].sum())
        returns += res.reward * alive
        successes |= res.success & alive
        lengths += alive
        env_steps += res.steps * alive
        if keep:
            obs_l.append(obs), mask_l.append(torch.as_tensor(alive.copy()))
            rew_l.append(torch.as_tensor(res.reward * alive, dtype=torch.float32)), extras_l.append(extras)
        alive &= ~(res.terminated | res.truncated | (successes if end_on_success else False))
        obs = normalizer.obs(torch.as_tensor(res.obs, dtype=torch.float32))
    if counters is not None:
        counters.episodes += n_episodes
    if not keep:
        return EpisodeBatch(torch.empty(0), torch.empty(0), torch.empty(0), {}, returns, successes, lengths,
                            env_steps)
    return EpisodeBatch(
        torch.stack(obs_l), torch.stack(mask_l), torch.stack(rew_l),
        {k: torch.stack([e[k] for e in extras_l]) for k in extras_l[0]}, returns, successes, lengths, env_steps,
    )


def evaluate(env: ChunkVecEnv, normalizer: Normalizer, act_fn: Callable[[torch.Tensor], torch.Tensor],
             state_ids: np.ndarray, end_on_success: bool = False) -> tuple[np.ndarray, np.ndarray, int]:
    """Returns and successes of one episode from each state id, in batches of env.num_envs, and the env
    steps the evaluation took. end_on_success: episodes end at their first success (success rates
    are unchanged: success is 'at any step', and every env samples the same noise either way)."""
    rets, succ, steps = [], [], 0
    for start in range(0, len(state_ids), env.num_envs):
        ids = state_ids[start:start + env.num_envs]
        ids = np.resize(ids, env.num_envs)  # a last partial batch is padded by repeating its ids
        b = collect_episodes(env, normalizer, lambda o: (act_fn(o), {}), ids, keep=False,
                             end_on_success=end_on_success, skip_ended=True)
        k = min(env.num_envs, len(state_ids) - start)
        rets.append(b.returns[:k]), succ.append(b.successes[:k])
        steps += int(b.env_steps[:k].sum())
    return np.concatenate(rets), np.concatenate(succ), steps
