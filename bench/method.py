"""The method contract. A method is one file with one `@register_method("name")` class:

    @register_method("my_method")
    class MyMethod(Method):
        Config = MyConfig           # dataclass of hyperparameters, reference defaults documented
        policy_family = "diffusion" # which pretrained family it fine-tunes: diffusion | gaussian | flow
        presets = {"locomotion": {...}, "manipulation": {...}}   # per suite family or suite name
        def __init__(self, cfg, ctx): ...
        def train_iteration(self) -> dict[str, float]: ...       # collect + update, scalar metrics
        def act(self, obs, deterministic=True, generator=None)   # normalized obs -> normalized chunks (inherited)

Everything else (budgets, seeding, evaluation, results) belongs to the harness.
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np
import torch

from bench.config import Budget
from bench.data import Normalizer
from bench.export import EvalParts, act_with
from bench.policies.diffusion import SamplerConfig
from bench.rollout import Counters, StepCollector
from bench.seeding import derive_seed
from bench.suite import ChunkVecEnv, EnvSpec

EVAL_SAMPLER = SamplerConfig("ddpm")
# each family's common evaluation sampler, beside a method's own: every row is scored under both, and
# methods of one family are compared under the common one (DDPM over all K steps, the Gaussian's mean,
# the flow's noise-free ODE)
COMMON_SAMPLERS = {"diffusion": "ddpm", "gaussian": "gaussian-mean", "flow": "flow-ode"}


@dataclass(kw_only=True)
class TrialContext:
    """What the harness hands a method (built by keyword, once, by the trial)."""

    suite: Any
    task: str
    policy_spec: EnvSpec  # what the policy sees: the env's spec with the observation history stacked (To x obs)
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
    env_spec: EnvSpec | None = None  # the env's own spec (with the trial's chunk settings)
    collectors: list[StepCollector] = field(default_factory=list)
    pretrain_seed: int = 0  # the seed behaviour cloning split and fitted the demos with
    pretrain_config: Any = None  # behaviour cloning's PretrainConfig: its demonstrations' source, its held-out share

    @property
    def pretrain_holdout(self) -> float:
        """The fraction of demo episodes behaviour cloning held out."""
        return self.pretrain_config.holdout if self.pretrain_config is not None else 0.0

    def step_collector(self) -> StepCollector:
        """A continuing-rollout collector over the training env; its collections stop at the budget."""
        col = StepCollector(self.env, self.normalizer, self.counters, self.steps_left)
        self.collectors.append(col)
        return col

    def steps_left(self) -> int:
        """Env steps left in the trial's budget: rollouts take no more than it takes to reach it."""
        return max(0, self.budget.env_steps - self.counters.env_steps)

    def begin_segment(self, k: int) -> None:
        """Start fresh episodes in every training env from an RNG seeded by (env seed, k). Called once
        when fine-tuning starts (k = 0); afterwards training episodes run to their natural end across
        evaluation points. A resumed trial whose env cannot snapshot restarts here (k = its last
        evaluation index) and is recorded as resume_exact = False."""
        self.env.reseed(derive_seed(self.env_seed, "segment", k))
        for col in self.collectors:
            col.restart()

    def training_state(self) -> dict[str, Any]:
        """What continues across a checkpoint besides the method: the training env's snapshot (None
        when it cannot snapshot) and each collector's running episodes."""
        return {"env": self.env.get_state(), "collectors": [col.get_state() for col in self.collectors]}

    def restore_training_state(self, state: dict[str, Any] | None, k: int) -> bool:
        """Restore training_state(); -> whether the resume is exact. Without an env snapshot, episodes
        restart (begin_segment(k)): exact only for methods without continuing rollouts (group methods
        reset every env to given states each iteration)."""
        if state is not None and state["env"] is not None:
            self.env.set_state(state["env"])
            for col, st in zip(self.collectors, state["collectors"], strict=True):
                col.set_state(st)
            return True
        self.begin_segment(k)
        return not self.collectors

    def next_group_states(self, n_groups: int, group_size: int, iteration: int) -> np.ndarray:
        """(n_groups * group_size,) state ids: G consecutive envs share one initial state."""
        base = np.random.default_rng([self.group_state_seed, iteration]).integers(0, 2**31 - 1, n_groups)
        return np.repeat(base, group_size)


class Method(ABC):
    name: ClassVar[str]
    Config: ClassVar[type]
    policy_family: ClassVar[str] = "diffusion"  # the pretrained family it fine-tunes (ctx.policy is the network)
    presets: ClassVar[dict[str, dict[str, Any]]] = {}
    needs_group_resets: ClassVar[bool] = False
    # the sampler the harness evaluates this method's policy with (recorded in every row, `bench list`)
    eval_sampler: ClassVar[str] = "ddpm"
    # policy settings (e.g. network sizes) for `init=scratch`, applied before the user's policy.* overrides
    scratch_policy: ClassVar[dict[str, Any]] = {}
    # attributes that state_dict() leaves out because __init__ rebuilds them from the config and the
    # context on resume (samplers, collectors, parameter lists); every other attribute is checkpointed,
    # and a test fails on one that is neither (see state_dict)
    transient: ClassVar[tuple[str, ...]] = ("sampler", "collector")
    # the config fields a budget's rollout size sets (Budget.rollout, Suite.budget_overrides): declared, not
    # matched by name; a budget sets those of them that the config has (a method whose config lacks one
    # runs with its own value there: fair comparisons need them all, and the contract tests say which is
    # missing); n_envs is also what the harness builds the training env with (n_envs(cfg))
    rollout_fields: ClassVar[tuple[str, ...]] = ("n_envs", "n_steps", "batch_size", "update_epochs")
    # config fields renamed after results were published: {new name: old name}. Config hashes (trial ids)
    # use the old names, so the trials already in results tables keep their ids.
    hash_aliases: ClassVar[dict[str, str]] = {}
    # config fields added after results were published: {name: default}. Left out of config hashes while at
    # their default, so a new option does not change the id of trials that never used it.
    later_defaults: ClassVar[dict[str, Any]] = {}
    # {config field: (low, high)}: the range a value must lie in (inclusive), checked before any trial runs
    config_ranges: ClassVar[dict[str, tuple[float, float]]] = {}
    # {config field: allowed values}: for the fields that name a choice, checked the same way
    config_choices: ClassVar[dict[str, tuple[str, ...]]] = {}

    def __init__(self, cfg: Any, ctx: TrialContext):
        self.cfg, self.ctx = cfg, ctx

    @staticmethod
    def n_envs(cfg: Any) -> int:
        return cfg.n_envs

    @classmethod
    def env_steps_per_iteration(cls, cfg: Any, env_spec: EnvSpec) -> int:
        """Env steps one iteration collects: n_envs x n_steps chunk steps x act_steps (continuing
        rollouts). Used to plan budgets (`bench run --dry-run`, `bench list`)."""
        return cls.n_envs(cfg) * cfg.n_steps * env_spec.act_steps

    def planned_iterations(self) -> int:
        """Iterations the budget allows at env_steps_per_iteration each (a lower bound where episodes or
        chunks end early)."""
        per_iteration = self.env_steps_per_iteration(self.cfg, self.ctx.policy_spec)
        return max(1, -(-self.ctx.budget.env_steps // max(1, per_iteration)))

    @abstractmethod
    def train_iteration(self) -> dict[str, float]:
        """One iteration: collect (through the context's collectors, which count env steps against the
        budget) and update; -> scalar metrics (finite floats), recorded per iteration in curves.parquet."""

    def act(self, obs: torch.Tensor, deterministic: bool = True,
            generator: torch.Generator | None = None) -> torch.Tensor:
        """Evaluation actions (normalized chunks). The harness's protocol: diffusion policies sample
        with DDPM over all K steps (natural std floored at 1e-3, no noise at the last step),
        Gaussian policies act with their mean, flow policies with their noise-free Euler ODE from a random
        start. Noise comes from `generator` (the harness's evaluator passes its common-random-number
        generator; default: the trial's). A method that fine-tunes another sampler returns it
        from `eval_sampler_config` (MixGRPO's and Neighbor GRPO's ODE; docs/reference/methods.md says so) and
        returns more from `eval_parts` when evaluation needs it (DPPO's frozen early steps). Exported
        policies act through the same `bench.export.act_with`, so they reproduce these actions."""
        gen = generator if generator is not None else self.ctx.generator
        return act_with(self.ctx.policy, self.eval_parts(), obs, gen, deterministic)

    def eval_parts(self) -> EvalParts:
        """What `act` evaluates with (and what an exported policy keeps): the diffusion sampler, plus
        any frozen network that runs the first denoising steps."""
        return EvalParts(self.eval_sampler_config() if self.policy_family == "diffusion" else None)

    def common_parts(self) -> EvalParts:
        """This method's policy under its family's common sampler (COMMON_SAMPLERS): for diffusion, DDPM
        over all K steps in place of its own sampler, with any frozen network of `eval_parts` (DPPO's
        early steps, which are part of its policy)."""
        parts = self.eval_parts()
        return replace(parts, sampler=EVAL_SAMPLER) if self.policy_family == "diffusion" else parts

    def sampler_label(self) -> str:
        """The evaluation sampler's label as the evaluation config says it: the diffusion sampler's kind,
        `gaussian-mean`, `flow-ode`. `eval_sampler` (what rows and `bench list` record) must equal it
        (`bench check` and the registry tests check so)."""
        family = {"gaussian": "gaussian-mean", "flow": "flow-ode"}
        return family.get(self.policy_family) or self.eval_sampler_config().kind

    def eval_sampler_config(self) -> SamplerConfig:
        """The diffusion sampler `act` evaluates with (named by `eval_sampler`); methods that fine-tune
        another sampler (the ODE of MixGRPO and Neighbor GRPO) return theirs."""
        return EVAL_SAMPLER

    def networks(self) -> dict[str, torch.nn.Module]:
        """The networks this method owns, by name, which the harness places on the trial's device. Default:
        every attribute that is an nn.Module (policies, critics, frozen copies, noise networks); a method
        that keeps networks elsewhere (in a list or dict) overrides this to declare them."""
        return {k: v for k, v in vars(self).items() if isinstance(v, torch.nn.Module)}

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume fine-tuning, collected generically: every attribute that has
        a state_dict() (networks, optimizers, reward scalers), plus plain numbers and tensors
        (iteration counters). Configs, the context and the `transient` attributes are rebuilt, not saved."""
        out: dict[str, Any] = {"policy": self.ctx.policy.state_dict()}
        for k, v in vars(self).items():
            if k in ("ctx", "cfg") or k in self.transient or v is self.ctx.policy:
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
            if k in self.transient:  # rebuilt by __init__ (checkpoints of earlier versions may hold it)
                continue
            cur = getattr(self, k)
            if hasattr(cur, "load_state_dict"):
                cur.load_state_dict(v)
            else:
                setattr(self, k, v)


class GroupMethod(Method):
    """A critic-free method that runs group rollouts (bench.groups): its config has n_groups and
    group_size, and it needs suites with identical-state resets."""

    needs_group_resets: ClassVar[bool] = True
    rollout_fields: ClassVar[tuple[str, ...]] = ("n_groups", "group_size", "batch_size", "update_epochs")

    @staticmethod
    def n_envs(cfg: Any) -> int:
        return cfg.n_groups * cfg.group_size

    @classmethod
    def env_steps_per_iteration(cls, cfg: Any, env_spec: EnvSpec) -> int:
        """At most n_groups x G whole episodes (fewer steps where episodes end before the time limit)."""
        return cls.n_envs(cfg) * env_spec.max_episode_steps

