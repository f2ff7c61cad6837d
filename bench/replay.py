"""A replay buffer of executed action chunks for off-policy methods (bench.offpolicy).

One row per chunk transition (one decision point of one env):
    obs (obs_dim,)      normalized, history-stacked observation the chunk was chosen at
    act (*act_shape)    what the method stores for it: the executed chunk (Ta, Da) in [-1, 1], or the
                        steering noise of DSRL-SAC
    reward ()           the chunk's env rewards summed (its act_steps env steps)
    next_obs (obs_dim,) the observation after the chunk, before any reset (the final one of an episode)
    terminated ()       a true terminal: the target does not bootstrap. Time limits (truncation) are
                        not terminals: their targets bootstrap from next_obs
A ring of `capacity` rows; sampling is uniform over the rows held, from the caller's generator. Its
state (the rows held and the write position) goes into the trial's checkpoint, so a resumed trial
samples exactly the batches an uninterrupted one does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch


@dataclass
class ReplayBatch:
    obs: torch.Tensor  # (B, obs_dim)
    act: torch.Tensor  # (B, *act_shape)
    reward: torch.Tensor  # (B,)
    next_obs: torch.Tensor  # (B, obs_dim)
    terminated: torch.Tensor  # (B,) float, 1.0 where the transition ended in a true terminal


class ReplayBuffer:
    FIELDS = ("obs", "act", "reward", "next_obs", "terminated")

    def __init__(self, capacity: int, obs_dim: int, act_shape: tuple[int, ...]):
        if capacity < 1:
            raise ValueError(f"replay capacity must be at least 1, got {capacity}")
        self.capacity, self.obs_dim, self.act_shape = capacity, obs_dim, tuple(act_shape)
        self.size = self.pos = 0
        self.added = 0  # rows ever added
        # grown on demand (doubling, up to capacity): a 1M-row buffer of a short trial stays small
        self._data = self._empty(0)

    def _empty(self, n: int) -> dict[str, torch.Tensor]:
        return {"obs": torch.zeros(n, self.obs_dim), "act": torch.zeros(n, *self.act_shape),
                "reward": torch.zeros(n), "next_obs": torch.zeros(n, self.obs_dim), "terminated": torch.zeros(n)}

    def _reserve(self, n: int) -> None:
        have = len(self._data["reward"])
        if n <= have:
            return
        new = min(self.capacity, max(n, 2 * have, 1024))
        grown = self._empty(new)
        for k, v in self._data.items():
            grown[k][:have] = v
        self._data = grown

    def __len__(self) -> int:
        return self.size

    def add(self, obs: torch.Tensor, act: torch.Tensor, reward: torch.Tensor, next_obs: torch.Tensor,
            terminated: torch.Tensor) -> None:
        """Append N rows: obs (N, obs_dim), act (N, *act_shape), reward (N,), next_obs (N, obs_dim),
        terminated (N,) bool. The oldest rows are overwritten once the buffer is full."""
        rows = {"obs": obs, "act": act, "reward": reward, "next_obs": next_obs, "terminated": terminated.float()}
        n = len(reward)
        keep = min(n, self.capacity)  # of more rows than the ring holds, the last ones
        self._reserve(min(self.capacity, self.size + keep))
        idx = (self.pos + n - keep + torch.arange(keep)) % self.capacity
        for k, v in rows.items():
            self._data[k][idx] = v[n - keep:].to(self._data[k].dtype)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.capacity, self.size + n)
        self.added += n

    def sample(self, batch_size: int, generator: torch.Generator) -> ReplayBatch:
        """batch_size rows drawn uniformly with replacement (as SB3's buffer) from the rows held."""
        if self.size == 0:
            raise RuntimeError("sampling from an empty replay buffer")
        idx = torch.randint(0, self.size, (batch_size,), generator=generator)
        return ReplayBatch(**{k: self._data[k][idx] for k in self.FIELDS})

    def states(self, batch_size: int, generator: torch.Generator) -> torch.Tensor:
        """(batch_size, obs_dim) observations drawn as `sample` draws rows (DSRL's distillation steps)."""
        idx = torch.randint(0, self.size, (batch_size,), generator=generator)
        return self._data["obs"][idx]

    def state_dict(self) -> dict[str, Any]:
        """The rows held (not the unused capacity) and the ring's position."""
        return {"size": self.size, "pos": self.pos, "added": self.added,
                **{k: v[: self.size].clone() for k, v in self._data.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.size, self.pos, self.added = int(state["size"]), int(state["pos"]), int(state["added"])
        self._data = self._empty(0)
        self._reserve(self.size)
        for k in self.FIELDS:
            self._data[k][: self.size] = state[k]
