"""The suite contract: tasks, their EnvSpecs, chunk-aware vector envs, demonstrations, scores."""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Literal

import numpy as np

from bench.config import Budget
from bench.data import Episode
from bench.errors import UserError


@dataclass(frozen=True)
class EnvSpec:
    """What the harness needs to know about one task."""

    task: str
    obs_dim: int
    act_dim: int
    max_episode_steps: int
    horizon_steps: int = 4  # Ta: action-chunk length the policy predicts
    act_steps: int = 4  # executed steps of each chunk (one "env step" of the policy MDP)
    score: Literal["success", "return"] = "success"  # what normalized_score is built from
    return_random: float = 0.0  # references for 100 (R - random) / (expert - random)
    return_expert: float = 1.0
    obs_low: tuple[float, ...] | None = None  # bounds used to normalize when no demos exist
    obs_high: tuple[float, ...] | None = None
    eval_deterministic: bool = True  # evaluation samples near-deterministically (see policies)
    cond_steps: int = 1  # To: observations the policy is conditioned on (see ObsHistory)


@dataclass
class ChunkStep:
    """Result of executing one action chunk in every env. Shapes: (n_envs, ...)."""

    obs: np.ndarray  # next observation; the reset observation where an episode ended
    reward: np.ndarray  # rewards summed over the executed steps of the chunk
    terminated: np.ndarray  # bool
    truncated: np.ndarray  # bool (time limit); bootstrap from final_obs
    final_obs: np.ndarray  # the last observation of the chunk, before any reset
    success: np.ndarray  # bool: success reached at some step of this chunk
    steps: np.ndarray  # int: env steps executed (< act_steps when an episode ended mid-chunk)


class ChunkVecEnv(ABC):
    """A vector env that executes whole action chunks and resets ended episodes itself.

    Gymnasium's vector envs step every sub-env once per call, so after an autoreset they would run
    the rest of a stale chunk in the new episode; executing chunks per env avoids that.
    `reset(state_ids)`: envs given the same id start from bitwise-identical states (GRPO groups,
    fixed evaluation states); `None` draws fresh states from each env's own seeded RNG.
    """

    num_envs: int
    spec: EnvSpec
    # True where step_chunk takes `active`: the harness's evaluation then stops simulating envs whose
    # episode has ended (their steps would be masked out anyway)
    partial_steps: ClassVar[bool] = False

    @abstractmethod
    def reset(self, state_ids: np.ndarray | None = None) -> np.ndarray: ...

    def reseed(self, seed: int) -> None:
        """Restart the RNG that draws fresh initial states (at trial segment boundaries)."""
        self._rng = np.random.default_rng(seed)

    @abstractmethod
    def step_chunk(self, actions: np.ndarray) -> ChunkStep:
        """actions: (n_envs, act_steps, act_dim) in the env's own action units. Where `partial_steps`, an
        optional `active` (n_envs,) bool leaves the envs outside it as they are: no step, zero reward and
        steps, their current observation as obs and final_obs."""

    def get_state(self) -> dict | None:
        """A snapshot of everything that determines future step_chunk/reset(None) outputs: each
        sub-env's simulator state, episode counters, goals, the RNG that draws fresh initial states.
        Plain data only: numpy arrays, Python numbers/bools/str/None, and lists/tuples/dicts of them
        (no objects; it is saved in a checkpoint loaded with torch.load(weights_only=True) after
        `state_to_tensors`). None = this env cannot snapshot (the harness then restarts episodes)."""
        return None

    def set_state(self, state: dict) -> None:
        """Restore a get_state() snapshot into an env built the same way (same suite, task, n_envs, seed)."""
        raise NotImplementedError(f"{type(self).__name__} cannot restore a snapshot")

    def close(self) -> None:  # noqa: B027 - optional hook
        pass


def map_leaves(obj: Any, fn) -> Any:
    """fn applied to every leaf of nested dicts / lists / tuples (containers keep their type)."""
    if isinstance(obj, dict):
        return {k: map_leaves(v, fn) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(map_leaves(v, fn) for v in obj)
    return fn(obj)


def _to_tensor(leaf: Any) -> Any:
    import torch

    if isinstance(leaf, (np.ndarray, np.generic)):
        arr = np.asarray(leaf)  # a C-contiguous native-byte-order copy (np.ascontiguousarray makes 0-d 1-d)
        return torch.from_numpy(np.array(arr, dtype=arr.dtype.newbyteorder("="), order="C", copy=True))
    return leaf


def _to_array(leaf: Any) -> Any:
    import torch

    return leaf.detach().cpu().numpy() if isinstance(leaf, torch.Tensor) else leaf


def state_to_tensors(obj: Any) -> Any:
    """Checkpoint form of a get_state() snapshot: numpy arrays (and numpy scalars, as 0-d tensors)
    -> torch tensors (copies), recursively through dicts/lists/tuples; other leaves are kept."""
    return map_leaves(obj, _to_tensor)


def state_from_tensors(obj: Any) -> Any:
    """Inverse of `state_to_tensors`: torch tensors -> numpy arrays (numpy scalars come back 0-d)."""
    return map_leaves(obj, _to_array)


def stacked_spec(spec: EnvSpec) -> EnvSpec:
    """The policy-facing spec of an env wrapped in ObsHistory: obs_dim and bounds tiled To times."""
    To = spec.cond_steps
    if To == 1:
        return spec
    tile = (lambda b: None if b is None else tuple(b) * To)  # noqa: E731
    return replace(spec, obs_dim=spec.obs_dim * To, obs_low=tile(spec.obs_low), obs_high=tile(spec.obs_high))


class ObsHistory(ChunkVecEnv):
    """Observation-history conditioning: the policy sees its last To decision-point observations,
    oldest first, flattened to (n_envs, To * obs_dim); a new episode starts with To copies of its
    first observation."""

    def __init__(self, env: ChunkVecEnv, spec: EnvSpec):
        self.env, self.num_envs, self.spec = env, env.num_envs, stacked_spec(spec)
        self.To = spec.cond_steps
        self.hist = np.zeros((env.num_envs, self.To, spec.obs_dim))

    @property
    def partial_steps(self) -> bool:
        return self.env.partial_steps

    def reseed(self, seed):
        self.env.reseed(seed)

    def reset(self, state_ids=None):
        obs = self.env.reset(state_ids)
        self.hist[:] = obs[:, None]
        return self.hist.reshape(self.num_envs, -1).copy()

    def step_chunk(self, actions, active=None):
        res = self.env.step_chunk(actions) if active is None else self.env.step_chunk(actions, active)
        final = np.concatenate([self.hist[:, 1:], res.final_obs[:, None]], 1)
        ended = res.terminated | res.truncated
        self.hist = np.where(ended[:, None, None], res.obs[:, None], final)
        res.final_obs = final.reshape(self.num_envs, -1)
        res.obs = self.hist.reshape(self.num_envs, -1).copy()
        return res

    def get_state(self):
        inner = self.env.get_state()
        return None if inner is None else {"env": inner, "hist": self.hist.copy()}  # hist (n, To, obs_dim)

    def set_state(self, state):
        self.env.set_state(state["env"])
        self.hist = np.array(state["hist"], dtype=np.float64)

    def close(self):
        self.env.close()


class GymChunkVecEnv(ChunkVecEnv):
    """ChunkVecEnv over a list of single gymnasium envs (`step`, `close`), stepped in-process (IPC costs more than it
    saves on two cores). `reset_to(env, state_id)` puts one env into the identical state for an id.
    Snapshots need both suite hooks: `snapshot_fn(env) -> dict` (plain data, see bench.snapshot)
    and `restore_fn(env, dict)`, which set_state calls on an env just reset with reset_to(env, 0),
    so attributes an episode creates (and views into simulator memory) already exist."""

    partial_steps = True

    def __init__(self, envs: list[Any], spec: EnvSpec, seed: int, reset_to, success_fn=None,
                 snapshot_fn: Callable[[Any], dict] | None = None,
                 restore_fn: Callable[[Any, dict], None] | None = None):
        self.envs, self.spec, self.num_envs = envs, spec, len(envs)
        self._reset_to, self._success_fn = reset_to, success_fn or (lambda info: bool(info.get("success", 0)))
        self._snapshot_fn, self._restore_fn = snapshot_fn, restore_fn
        self._rng = np.random.default_rng(seed)
        self._t = np.zeros(self.num_envs, dtype=np.int64)
        self._obs = np.zeros((self.num_envs, spec.obs_dim))

    def _fresh(self, i: int) -> np.ndarray:
        obs = self._reset_to(self.envs[i], int(self._rng.integers(2**31 - 1)))
        self._t[i] = 0
        return np.asarray(obs, dtype=np.float64)

    def reset(self, state_ids=None):
        for i in range(self.num_envs):
            if state_ids is None:
                self._obs[i] = self._fresh(i)
            else:
                self._obs[i] = np.asarray(self._reset_to(self.envs[i], int(state_ids[i])), dtype=np.float64)
                self._t[i] = 0
        return self._obs.copy()

    def step_chunk(self, actions, active=None):
        n, d = self.num_envs, self.spec.obs_dim
        out = ChunkStep(np.zeros((n, d)), np.zeros(n), np.zeros(n, bool), np.zeros(n, bool),
                        np.zeros((n, d)), np.zeros(n, bool), np.zeros(n, np.int64))
        for i, env in enumerate(self.envs):
            obs = self._obs[i]
            if active is not None and not active[i]:
                out.final_obs[i] = obs
                continue
            for a in actions[i]:
                obs, r, term, trunc, info = env.step(a)
                self._t[i] += 1
                out.reward[i] += float(r)
                out.steps[i] += 1
                out.success[i] |= self._success_fn(info)
                trunc = bool(trunc) or self._t[i] >= self.spec.max_episode_steps
                if term or trunc:
                    out.terminated[i], out.truncated[i] = bool(term), not bool(term)
                    break
            out.final_obs[i] = obs
            self._obs[i] = self._fresh(i) if (out.terminated[i] or out.truncated[i]) else obs
        out.obs[:] = self._obs
        return out

    def get_state(self):
        if self._snapshot_fn is None or self._restore_fn is None:
            return None
        return {"t": self._t.copy(), "obs": self._obs.copy(), "rng": self._rng.bit_generator.state,
                "envs": [self._snapshot_fn(env) for env in self.envs]}  # t (n,), obs (n, obs_dim)

    def set_state(self, state):
        if self._restore_fn is None:
            raise NotImplementedError("this suite gives GymChunkVecEnv no restore_fn")
        if len(state["envs"]) != self.num_envs:
            raise ValueError(f"snapshot of {len(state['envs'])} envs restored into {self.num_envs}")
        from bench.snapshot import generator_from_state

        for env, sub in zip(self.envs, state["envs"]):
            self._reset_to(env, 0)
            self._restore_fn(env, sub)
        self._t[:] = state["t"]
        self._obs[:] = state["obs"]
        self._rng = generator_from_state(state["rng"])

    def close(self):
        for env in self.envs:
            env.close()


# State ids: training resets, demonstrations and group states draw their ids below EVAL_STATE_BASE;
# the harness evaluates from ids at EVAL_STATE_BASE and above, so that no evaluation episode starts
# where a training or demonstration episode did.
EVAL_STATE_BASE = 2**32


class Suite(ABC):
    """Subclass, decorate with `@register_suite("name")`, and fill in the class attributes."""

    name: ClassVar[str]
    tasks: ClassVar[tuple[str, ...]]
    default_tasks: ClassVar[tuple[str, ...]]
    preset_family: ClassVar[str] = "toy"  # selects method presets: toy | locomotion | manipulation
    eval_rule: ClassVar[str] = ""  # one line stating the evaluation protocol, written into results
    requires: ClassVar[tuple[tuple[str, str], ...]] = ()  # (module to import, pip requirement) pairs
    task_groups: ClassVar[dict[str, tuple[str, ...]]] = {}  # names --tasks accepts for several tasks
    max_eval_envs: ClassVar[int] = 64  # at most this many parallel evaluation envs (memory, start-up time)
    # (camera name, render upside down) for `bench eval --video`; None: a camera the video code prefers
    video_camera: ClassVar[tuple[str, bool] | None] = None
    # whether reset(state_ids) gives bitwise-identical initial states to envs with the same id, which
    # group methods (GRPO and its family) need; a suite that cannot do it sets False and they are refused
    supports_group_resets: ClassVar[bool] = True

    def check_available(self) -> None:
        """Raise UserError naming the first missing optional dependency in `requires`, if any."""
        for module, requirement in self.requires:
            try:
                importlib.import_module(module)
            except ImportError:
                raise UserError(f"suite {self.name!r} needs {module}: pip install '{requirement}'") from None

    @abstractmethod
    def spec(self, task: str) -> EnvSpec: ...

    @abstractmethod
    def make_env(self, task: str, n_envs: int, seed: int) -> ChunkVecEnv:
        """The training env: `n_envs` envs whose fresh resets draw state ids below EVAL_STATE_BASE."""

    def make_eval_env(self, task: str, n_envs: int, seed: int) -> ChunkVecEnv:
        """The env the harness evaluates on, reset only to ids >= EVAL_STATE_BASE. A suite whose
        states come from a finite set (Meta-World's goals) returns an env on a held-out set here;
        by default, the training env (its ids alone keep evaluation states apart)."""
        return self.make_env(task, n_envs, seed)

    @abstractmethod
    def demos(self, task: str, n_episodes: int, seed: int) -> list[Episode]:
        """Deterministic in `seed`; the harness caches the result by content hash."""

    def demo_provenance(self, task: str) -> dict[str, Any]:
        """What produced the demos (expert, noise); part of the cache key."""
        return {}

    def robomimic_obs_keys(self, task: str) -> tuple[str, ...]:
        """The robomimic observation keys whose concatenation, in this order, is the task's observation
        (the default of `--set policy.demo_obs_keys`); () where none map onto it."""
        return ()

    def policy_overrides(self, task: str) -> dict[str, Any]:
        """Suite-wide policy architecture settings (shared by every method, part of the cache key)."""
        return {}

    def official_evaluation(self, task: str, agent, episodes: int, seed: int) -> dict[str, Any]:
        """The simulator's own evaluator on `agent` (`eval_action(obs (B, obs_dim)) -> actions (B, act_dim)`,
        `reset(mask (B,))`), raw observations and actions -> {"success_rate", "return_mean", "episodes", ...}.
        Suites without one raise UserError (`bench eval --protocol official`)."""
        from bench.errors import UserError

        raise UserError(f"suite {self.name!r} has no official evaluator; use --protocol bench")

    def speedups(self) -> dict[str, Callable[[bool], None]]:
        """Bit-identical speed-ups this suite installs, by name, each a switch(enabled): `bench perf`
        measures the env ceiling with each off and on in the same run."""
        return {}

    # Per budget name, the fields this suite sets (episode lengths differ: env steps, evaluation points and
    # rollout sizes are chosen so that every method runs >= 10 iterations at quick, >= 50 at standard).
    budget_overrides: ClassVar[dict[str, dict[str, Any]]] = {}

    def budget(self, budget: Budget) -> Budget:
        """The named budget as this suite runs it: `budget_overrides[budget.name]` applied (its
        "rollout" entries update the rollout sizes). Subclasses may adjust further."""
        over = dict(self.budget_overrides.get(budget.name, {}))
        rollout = {**budget.rollout, **over.pop("rollout", {})}
        return replace(budget, **over, rollout=rollout)

    def normalized_score(self, task: str, returns: np.ndarray, successes: np.ndarray) -> np.ndarray:
        env_spec = self.spec(task)
        if env_spec.score == "success":
            return 100.0 * successes.astype(np.float64)
        return 100.0 * (returns - env_spec.return_random) / (env_spec.return_expert - env_spec.return_random)

    def resolve_tasks(self, text: str | None) -> list[str]:
        if text is None:
            return list(self.default_tasks)
        names = list(self.tasks) if text == "all" else [t.strip() for t in text.split(",") if t.strip()]
        names = [n for t in names for n in self.task_groups.get(t, (t,))]  # named groups, e.g. MT10
        if not names:
            raise UserError("empty task list; give task names separated by commas, or 'all'")
        for t in names:
            if t not in self.tasks:
                import difflib

                close = difflib.get_close_matches(t, self.tasks, n=1)
                raise UserError(
                    f"unknown task {t!r} for suite {self.name!r}; known: {', '.join(self.tasks)}"
                    + (f". Did you mean {close[0]!r}?" if close else "")
                )
        return list(dict.fromkeys(names))


@contextmanager
def preserved_global_rng():
    """Restore Python's, numpy's and torch's global RNG states afterwards: simulators and expert
    trainers reseed them, and a trial's policy initialisation must not depend on whether its demos
    came from the cache or were generated just now."""
    import random

    import torch

    states = random.getstate(), np.random.get_state(), torch.get_rng_state()
    try:
        yield
    finally:
        random.setstate(states[0]), np.random.set_state(states[1]), torch.set_rng_state(states[2])


def wrap_env(env, env_spec):
    """Apply the trial's chunk override and, for To > 1, observation history to a suite's env
    (training and evaluation envs alike)."""
    env.spec = env_spec  # act_steps may be overridden (ChunkConfig); obs_dim stays the env's own
    return ObsHistory(env, env_spec) if env_spec.cond_steps > 1 else env
