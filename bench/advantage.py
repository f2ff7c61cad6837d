"""Advantage machinery shared by methods: GAE with truncation bootstrapping, running reward scaling,
group-relative advantages."""

from __future__ import annotations

import numpy as np
import torch


def gae(rewards, values, next_values, terminated, ended, gamma: float, lam: float):
    """Generalized advantage estimation over T steps of N envs (all tensors (T, N)).

    next_values[t] is V of the observation after step t *within the same episode*: for a truncated
    step, V(final_obs); terminated steps are not bootstrapped. `ended` (terminated | truncated) cuts
    the lambda recursion at episode boundaries. Returns (advantages, returns), each (T, N).
    """
    T = rewards.shape[0]
    not_term = (~terminated).to(rewards.dtype)
    not_end = (~ended).to(rewards.dtype)
    deltas = rewards + gamma * next_values * not_term - values
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in range(T - 1, -1, -1):
        last = deltas[t] + gamma * lam * not_end[t] * last
        adv[t] = last
    return adv, adv + values


class RunningReturnStd:
    """DPPO's reward scaling: rewards divided by a running std of the discounted return, then clipped.

    As the reference: the running return uses gamma = 0.99 whatever the task's discount, the
    variance update divides M2 by (count - 1), and scaled rewards are clipped to +-clip (10)."""

    def __init__(self, n_envs: int, gamma: float = 0.99, clip: float = 10.0, eps: float = 1e-8):
        self.gamma, self.clip, self.eps = gamma, clip, eps
        self.ret = np.zeros(n_envs)
        self.count, self.mean, self.var = 1e-4, 0.0, 1.0

    def _update(self, x: np.ndarray) -> None:
        b_mean, b_var, b_n = x.mean(), x.var(), x.size
        delta, tot = b_mean - self.mean, self.count + b_n
        self.mean += delta * b_n / tot
        self.var = (self.var * self.count + b_var * b_n + delta**2 * self.count * b_n / tot) / (tot - 1)
        self.count = tot

    def __call__(self, rewards: np.ndarray, ended: np.ndarray) -> np.ndarray:
        """rewards, ended (T, N) -> scaled rewards (T, N), clipped to +-clip."""
        rets = np.zeros_like(rewards)
        for t in range(len(rewards)):
            self.ret = self.ret * self.gamma + rewards[t]
            rets[t] = self.ret
            self.ret = self.ret * (1 - ended[t])
        self._update(rets)
        return np.clip(rewards / np.sqrt(self.var + self.eps), -self.clip, self.clip)

    def state_dict(self) -> dict:
        return {"ret": torch.as_tensor(self.ret), "count": self.count, "mean": self.mean, "var": self.var}

    def load_state_dict(self, state: dict) -> None:
        self.ret = state["ret"].numpy().copy()
        self.count, self.mean, self.var = state["count"], state["mean"], state["var"]


def group_advantages(scores: np.ndarray, mode: str = "std", p: float = 0.8, clip: float = 5.0,
                     eps: float = 1e-8, ddof: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """scores (n_groups, G) -> (advantages (n_groups, G), zero-variance group mask (n_groups,)).

    std: (r - mean_g) / (std_g + eps); none: r - mean_g; global_std: (r - mean_g) / (std_batch + eps);
    quasi_norm: sqrt(G) c / ||c||_p with c = r - mean_g (p = 2 gives the population-std form).
    ddof: 0 the population std (numpy's default, Flow-GRPO), 1 the unbiased one (torch's, MixGRPO).
    """
    c = scores - scores.mean(1, keepdims=True)
    degenerate = np.all(np.abs(c) < 1e-12, axis=1)
    if mode == "std":
        adv = c / (scores.std(1, keepdims=True, ddof=ddof) + eps)
    elif mode == "none":
        adv = c
    elif mode == "global_std":
        adv = c / (scores.std(ddof=ddof) + eps)
    elif mode == "quasi_norm":
        norm = (np.abs(c) ** p).sum(1, keepdims=True) ** (1 / p)
        adv = np.sqrt(scores.shape[1]) * c / (norm + eps)
    else:
        raise ValueError(f"unknown advantage mode {mode!r}; accepted: std, none, global_std, quasi_norm")
    adv = np.where(degenerate[:, None], 0.0, adv)
    return np.clip(adv, -clip, clip), degenerate
