"""The method contract. A method is one file with one `@register_method("name")` class:

    @register_method("my_method")
    class MyMethod(Method):
        Config = MyConfig           # dataclass of hyperparameters, reference defaults documented
        policy = "diffusion"        # which pretrained family it fine-tunes: diffusion | gaussian
        presets = {"locomotion": {...}, "manipulation": {...}}   # per suite family or suite name
        def __init__(self, cfg, ctx): ...
        def train_iteration(self) -> dict[str, float]: ...       # collect + update, scalar metrics
        def act(self, obs, deterministic=True): ...              # normalized obs -> normalized chunks

Everything else (budgets, seeding, evaluation, results) belongs to the harness.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch

from bench.config import Budget
from bench.data import Normalizer
from bench.policies.diffusion import SamplerConfig
from bench.rollout import Counters, StepCollector
from bench.seeding import derive_seed
from suites.base import ChunkVecEnv, EnvSpec

EVAL_SAMPLER = SamplerConfig("ddpm")


@dataclass
class TrialContext:
    """What the harness hands a method."""

    suite: Any
    task: str
    spec: EnvSpec
    budget: Budget
    seed: int
    env: ChunkVecEnv  # training env with Method.n_envs(cfg) sub-envs
    normalizer: Normalizer
    policy: torch.nn.Module  # pretrained (or freshly initialised) policy, the method's own copy
    generator: torch.Generator
    counters: Counters
    group_state_seed: int  # base for the state ids of group rollouts
    pretrained: bool = True
    env_seed: int = 0
    raw_spec: EnvSpec | None = None  # the suite env's own spec (spec above is policy-facing: To stacked)
    collectors: list[StepCollector] = field(default_factory=list)

    def step_collector(self) -> StepCollector:
        col = StepCollector(self.env, self.normalizer, self.counters)
        self.collectors.append(col)
        return col

    def begin_segment(self, k: int) -> None:
        """Training is cut into segments at evaluation points: each starts fresh episodes from an
        RNG seeded by (env seed, k). A trial resumed from the checkpoint taken at a segment boundary
        therefore continues exactly as the uninterrupted trial does."""
        self.env.reseed(derive_seed(self.env_seed, "segment", k))
        for col in self.collectors:
            col.restart()

    def next_group_states(self, n_groups: int, group_size: int, iteration: int) -> np.ndarray:
        """(n_groups * group_size,) state ids: G consecutive envs share one initial state."""
        base = np.random.default_rng([self.group_state_seed, iteration]).integers(0, 2**31 - 1, n_groups)
        return np.repeat(base, group_size)


class Method:
    name: ClassVar[str]
    Config: ClassVar[type]
    policy: ClassVar[str] = "diffusion"
    presets: ClassVar[dict[str, dict[str, Any]]] = {}
    needs_group_resets: ClassVar[bool] = False

    def __init__(self, cfg: Any, ctx: TrialContext):
        self.cfg, self.ctx = cfg, ctx

    @staticmethod
    def n_envs(cfg: Any) -> int:
        return cfg.n_envs

    def train_iteration(self) -> dict[str, float]:
        raise NotImplementedError

    def act(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        """Evaluation actions (normalized chunks). The harness's protocol: diffusion policies sample
        with DDPM over all K steps (natural std floored at 1e-3, no noise at the last step),
        Gaussian policies act with their mean. A method overrides this only when its fine-tuned
        policy is a different sampler (e.g. Neighbor GRPO's ODE); the README says so."""
        if self.policy == "diffusion":
            return self.ctx.policy.sample(obs, EVAL_SAMPLER, train=False, generator=self.ctx.generator).actions
        return self.ctx.policy.sample(obs, self.ctx.generator, deterministic)[0]

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume fine-tuning, collected generically: every attribute that has
        a state_dict() (networks, optimizers, reward scalers), plus plain numbers and tensors
        (iteration counters). Configs, the context and collectors are rebuilt, not saved."""
        out: dict[str, Any] = {"policy": self.ctx.policy.state_dict()}
        for k, v in vars(self).items():
            if k in ("ctx", "cfg") or v is self.ctx.policy:
                continue
            if hasattr(v, "state_dict") and hasattr(v, "load_state_dict"):
                out[k] = v.state_dict()
            elif isinstance(v, (bool, int, float, torch.Tensor)):
                out[k] = v
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        state = copy.deepcopy(state)
        self.ctx.policy.load_state_dict(state.pop("policy"))
        for k, v in state.items():
            cur = getattr(self, k)
            if hasattr(cur, "load_state_dict"):
                cur.load_state_dict(v)
            else:
                setattr(self, k, v)


class GroupMethod(Method):
    """A critic-free method that runs group rollouts (bench.groups): its config has n_groups and
    group_size, and it needs suites with identical-state resets."""

    needs_group_resets: ClassVar[bool] = True

    @staticmethod
    def n_envs(cfg: Any) -> int:
        return cfg.n_groups * cfg.group_size
