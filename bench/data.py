"""Demonstration episodes (Minari-like fields), their on-disk cache, normalization and chunking."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch

from bench.errors import UserError
from bench.progress import note

T = TypeVar("T")

@dataclass
class Episode:
    observations: np.ndarray  # (T, obs_dim): the observation before each action
    actions: np.ndarray  # (T, act_dim)
    rewards: np.ndarray  # (T,)
    terminated: bool
    success: bool
    final_observation: np.ndarray | None = None  # (obs_dim,): the observation after the last action

    def __len__(self) -> int:
        return len(self.actions)


def noisy_expert_episode(obs: np.ndarray, step: Callable, expert_action: Callable[[np.ndarray], np.ndarray],
                         rng: np.random.Generator, noise_std: float, horizon: int, success_tail: int) -> Episode:
    """One demonstration from `obs`: each action is expert_action(obs) (act_dim,) plus N(0, noise_std^2)
    noise, clipped to [-1, 1]; `step(a)` is a Gymnasium step whose info carries "success". The episode
    ends at `horizon` steps or `success_tail` steps after its first success (the success is kept in view)."""
    O, A, R, first = [], [], [], None
    for t in range(horizon):
        a = expert_action(obs)
        a = np.clip(a + rng.normal(0.0, noise_std, a.shape[-1]), -1.0, 1.0)
        O.append(obs), A.append(a)
        obs, r, _, _, info = step(a)
        R.append(float(r))
        if first is None and info["success"]:
            first = t
        if first is not None and t >= first + success_tail:
            break
    return Episode(np.array(O), np.array(A), np.array(R), False, first is not None, np.array(obs))


def worse_operator(share: float, shortfall: float, aim: str) -> dict:
    """The provenance entry of mixed-quality demonstrations (part of their cache key), as the real suites
    declare them: the first round(share * n) of n episodes are a worse operator's, the expert aiming at
    `aim`, `shortfall` of the way short."""
    return {"share": share, "shortfall": shortfall,
            "episodes": f"the first round(share * n): the expert aiming at {aim}"}


def cache_dir() -> Path:
    """Demos and checkpoints live outside the repository: $DIFFRL_BENCH_CACHE or ~/.cache/diffrl-bench."""
    root = os.environ.get("DIFFRL_BENCH_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "diffrl-bench")
    return Path(root)


def directory_problem(path: Path) -> str | None:
    """Why `path` cannot serve as an output directory (it, or its nearest existing parent, is a file or not
    writable), or None when it is a writable directory or can be created. Nothing is created."""
    probe = Path(path)
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        return f"{probe} is a file, not a directory"
    if not os.access(probe, os.W_OK | os.X_OK):
        return f"{probe} is not writable"
    return None


def check_cache_dir() -> Path:
    """The cache directory, proven usable before any work (`directory_problem`); else a UserError."""
    root = cache_dir()
    if (problem := directory_problem(root)) is not None:
        raise UserError(f"cache directory {root}: {problem}; set DIFFRL_BENCH_CACHE to a writable directory")
    return root


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_or_build(path: Path, load: Callable[[Path], T], build: Callable[[Path], None], what: str) -> T:
    """A verified cache entry: `load(path)` (which must raise on a damaged file); a missing entry is
    built first with `build(path)`; a corrupt or truncated one is moved aside, rebuilt (builders are
    deterministic: the same bits) and reported in one warning line. A lock file next to the entry makes
    concurrent sweeps sharing the cache build it once."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.exists():
            try:
                return load(path)
            except Exception as exc:
                aside = path.with_name(f"{path.name}.corrupt-{time.strftime('%Y%m%d%H%M%S')}")
                os.replace(path, aside)
                print(f"bench: warning: {what} cache entry {path} is corrupt ({type(exc).__name__}); "
                      f"moved to {aside.name} and rebuilt", file=sys.stderr, flush=True)
        note(f"building {what} (cached for later trials)")
        t0 = time.perf_counter()
        build(path)
        note(f"built {what} in {time.perf_counter() - t0:.0f} s")
        return load(path)


def save_episodes(path: Path, episodes: list[Episode], provenance: dict) -> None:
    """One .npz with concatenated arrays and episode lengths, plus a JSON provenance file with the
    npz's SHA-256 (checked by load_episodes); atomic."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lengths = np.array([len(e) for e in episodes], dtype=np.int64)
    tmp = path.with_suffix(".tmp.npz")
    finals = [e.final_observation for e in episodes]
    np.savez(
        tmp,
        **({} if any(f is None for f in finals) else {"final_observations": np.stack(finals)}),
        observations=np.concatenate([e.observations for e in episodes]),
        actions=np.concatenate([e.actions for e in episodes]),
        rewards=np.concatenate([e.rewards for e in episodes]),
        lengths=lengths,
        terminated=np.array([e.terminated for e in episodes]),
        success=np.array([e.success for e in episodes]),
    )
    provenance = {**provenance, "sha256": file_sha256(tmp)}
    path.with_suffix(".json").write_text(json.dumps(provenance, indent=2, sort_keys=True, default=str))
    os.replace(tmp, path)


def load_episodes(path: Path) -> list[Episode]:
    """Raises ValueError when the file's SHA-256 differs from the one its provenance recorded."""
    meta = path.with_suffix(".json")
    recorded = json.loads(meta.read_text()).get("sha256") if meta.exists() else None
    if recorded is not None and file_sha256(path) != recorded:
        raise ValueError(f"{path.name}: content hash differs from the recorded one")
    with np.load(path) as z:
        ends = np.cumsum(z["lengths"])
        starts = ends - z["lengths"]
        finals = z["final_observations"] if "final_observations" in z else [None] * len(ends)
        return [
            Episode(z["observations"][s:e], z["actions"][s:e], z["rewards"][s:e], bool(t), bool(ok), final)
            for s, e, t, ok, final in zip(starts, ends, z["terminated"], z["success"], finals)
        ]


def demo_quality(episodes: list[Episode]) -> dict[str, float]:
    returns = np.array([e.rewards.sum() for e in episodes])
    return {
        "episodes": len(episodes),
        "transitions": int(sum(len(e) for e in episodes)),
        "return_mean": float(returns.mean()),
        "success_rate": float(np.mean([e.success for e in episodes])),
    }


class Normalizer(torch.nn.Module):
    """Affine maps of observations and actions to [-1, 1] from demo (or spec) min/max."""

    def __init__(self, obs_low, obs_high, act_low, act_high):
        super().__init__()
        for name, v in [("obs_low", obs_low), ("obs_high", obs_high), ("act_low", act_low), ("act_high", act_high)]:
            self.register_buffer(name, torch.as_tensor(np.asarray(v), dtype=torch.float32))

    @staticmethod
    def from_episodes(episodes: list[Episode]) -> Normalizer:
        obs = np.concatenate([e.observations for e in episodes])
        act = np.concatenate([e.actions for e in episodes])
        return Normalizer(obs.min(0), obs.max(0), act.min(0), act.max(0))

    @staticmethod
    def from_bounds(obs_low, obs_high, act_dim: int) -> Normalizer:
        return Normalizer(obs_low, obs_high, -np.ones(act_dim), np.ones(act_dim))

    @staticmethod
    def _fwd(x, lo, hi):
        return 2 * (x - lo) / torch.clamp(hi - lo, min=1e-6) - 1

    def tile(self, cond_steps: int) -> Normalizer:
        """The same map for observation histories of cond_steps stacked observations."""
        if cond_steps == 1:
            return self
        return Normalizer(self.obs_low.repeat(cond_steps), self.obs_high.repeat(cond_steps), self.act_low,
                          self.act_high)

    def obs(self, x: torch.Tensor) -> torch.Tensor:
        return self._fwd(x, self.obs_low, self.obs_high)

    def act(self, x: torch.Tensor) -> torch.Tensor:
        return self._fwd(x, self.act_low, self.act_high)

    def unact(self, a: torch.Tensor) -> torch.Tensor:
        """Normalized actions (clamped to [-1, 1]) back to env units."""
        span = self.act_high - self.act_low
        return (torch.clamp(a, -1.0, 1.0) + 1) / 2 * span + self.act_low


def chunk_dataset(episodes: list[Episode], horizon_steps: int, cond_steps: int = 1,
                  stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(obs, action chunks) pairs: obs (N, cond_steps * obs_dim), chunks (N, Ta, act_dim). Chunks never
    cross an episode end; the last chunks of an episode are padded by repeating its final action.
    With cond_steps To > 1, obs stacks the observations at t - (To-1) stride, ..., t (the policy's
    decision points, `stride` = act_steps apart), repeating the first one before the episode start."""
    obs, chunks = [], []
    for e in episodes:
        T = len(e)
        idx = np.minimum(np.arange(T)[:, None] + np.arange(horizon_steps)[None], T - 1)  # (T, Ta)
        hist = np.maximum(np.arange(T)[:, None] - stride * np.arange(cond_steps - 1, -1, -1)[None], 0)
        obs.append(e.observations[hist].reshape(T, -1))
        chunks.append(e.actions[idx])
    return np.concatenate(obs).astype(np.float32), np.concatenate(chunks).astype(np.float32)
