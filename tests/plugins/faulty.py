"""Plug-ins for reliability tests, loaded through $DIFFRL_BENCH_PLUGINS (so Ray workers see them too):
a method whose losses turn NaN, one that hoards memory, and a suite whose simulator process dies
mid-episode."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from bench.registry import register_method, register_suite
from methods.gaussian_ppo import GaussianPPO, GaussianPPOConfig
from suites.toy import ToySuite, ToyVecEnv


@dataclass(frozen=True)
class NaNConfig(GaussianPPOConfig):
    pass


@register_method("nan_ppo")
class NaNPPO(GaussianPPO):
    """Gaussian PPO whose reported loss becomes NaN on the second iteration."""

    Config = NaNConfig

    def train_iteration(self):
        out = super().train_iteration()
        self.calls = getattr(self, "calls", 0) + 1
        return {**out, "pg_loss": float("nan")} if self.calls >= 2 else out


@register_method("hungry_ppo")
class HungryPPO(GaussianPPO):
    """Gaussian PPO that hoards 100 MB at a time on its first iteration, up to 4 GB."""

    Config = NaNConfig

    def train_iteration(self):
        self.hoard = [np.ones(100 * 2**20 // 8) for _ in range(40)]
        return super().train_iteration()


class CrashingEnv(ToyVecEnv):
    def step_chunk(self, actions):
        self.steps_taken = getattr(self, "steps_taken", 0) + 1
        if self.steps_taken > 3:
            os._exit(11)  # the simulator takes its process down, as a segfault would
        return super().step_chunk(actions)


@register_suite("toy_crash")
class CrashingToySuite(ToySuite):
    tasks = ("bandit",)
    default_tasks = ("bandit",)

    def make_env(self, task, n_envs, seed):
        return CrashingEnv(task, self.SPECS[task], n_envs, seed)
