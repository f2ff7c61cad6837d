"""A trial's effective settings from its spec: one reading of the `--set` items (`key`, `method.key`,
`policy.key`, `budget.key`) for the CLI, the scheduler and the trial alike: the budget, the method
config (defaults -> presets -> rollout size -> init preset -> user), the shared policy's settings, and
the config hash that names the trial."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import torch

from bench.config import Budget, apply_overrides, customize_budget, get_budget, stable_hash
from bench.errors import UserError
from bench.pretrain import FAMILY_NAMES, PolicySettings, bc_steps_field
from bench.ranges import check_ranges
from bench.registry import METHODS, SUITES
from bench.seeding import derive_seed
from bench.spec import TrialSpec
from bench.suite import EnvSpec, Suite, stacked_spec


def split_overrides(overrides: dict[str, str], method: str) -> tuple[dict[str, str], dict[str, str]]:
    """-> (method overrides, policy overrides) that apply to `method` (budget.* items: budget_overrides)."""
    mine, pol = {}, {}
    for k, v in overrides.items():
        head, _, rest = k.partition(".")
        if head == "budget" and rest:
            continue
        if head == "policy" and rest:
            pol[rest] = v
        elif rest and head == method:
            mine[rest] = v
        elif not rest:
            mine[k] = v
    return mine, pol


def variant_label(spec: TrialSpec) -> str:
    """The settings a trial was given beyond its method's defaults (its --set items that apply to it), as
    the report labels its row: "" or e.g. "actor_lr=1e-5, policy.denoising_steps=10"."""
    over = dict(spec.overrides)
    method_cls = METHODS.get(spec.method)
    names = {f.name for f in fields(method_cls.Config)}
    mine, pol = split_overrides(over, spec.method)
    others = {bc_steps_field(f) for f in FAMILY_NAMES if f != method_cls.policy_family}  # another family's fit
    items = [f"{k}={_canonical(v)}" for k, v in sorted(mine.items()) if k in names]
    items += [f"policy.{k}={_canonical(v)}" for k, v in sorted(pol.items()) if k not in others]
    items += [f"{k}={_canonical(v)}" for k, v in sorted(over.items()) if k.startswith("budget.")]
    return ", ".join(items)


def _canonical(text: str) -> str:
    """A value as one spelling, so that 3e-5 and 3e-05 (a flag, a config file) name one variant."""
    for kind in (int, float):
        try:
            return repr(kind(text))
        except ValueError:
            pass
    return text


def resolve_budget(suite, name: str, overrides: dict[str, str]) -> Budget:
    """The named budget as the suite scales it, then the `--set budget.FIELD=VALUE` items."""
    over = {k.partition(".")[2]: v for k, v in overrides.items() if k.startswith("budget.")}
    return customize_budget(suite.budget(get_budget(name)), over)


def resolve_config(method_cls, suite, budget: Budget, overrides: dict[str, str], strict: bool = False):
    """defaults -> preset[suite preset family] -> preset[suite name] -> budget rollout size -> preset[init:*]
    -> user overrides. Unprefixed overrides apply only to methods that have the field."""
    cfg = method_cls.Config()
    names = {f.name for f in fields(cfg)}
    for key in (suite.preset_family, suite.name):
        cfg = apply_overrides(cfg, method_cls.presets.get(key, {}))
    # the budget's rollout size, for the rollout fields this method's config declares (a plug-in written
    # against Method alone need not have every field of the templates)
    sized = set(method_cls.rollout_fields) & names
    cfg = apply_overrides(cfg, {k: v for k, v in budget.rollout.items() if k in sized})
    user = {k: v for k, v in overrides.items() if strict or k in names}
    prefix = f"{method_cls.name}."
    init = apply_overrides(cfg, user, strict=strict, prefix=prefix).__dict__.get("init")
    if init and f"init:{init}" in method_cls.presets:
        cfg = apply_overrides(cfg, method_cls.presets[f"init:{init}"])
    return apply_overrides(cfg, user, strict=strict, prefix=prefix)


def policy_settings(suite, task: str, policy_overrides: dict[str, str]) -> PolicySettings:
    return PolicySettings().with_overrides({**suite.policy_overrides(task), **policy_overrides})


@dataclass(frozen=True)
class TrialPlan:
    """A trial's settings, resolved once from its spec: what the trial builds, what `--dry-run` estimates
    and what the rows record."""

    spec: TrialSpec
    suite: Suite
    method_cls: type
    budget: Budget
    cfg: Any  # the method's effective config
    settings: PolicySettings  # the shared policy's settings (its cache key)
    env_spec: EnvSpec  # the env's own spec with the trial's chunk settings
    policy_spec: EnvSpec  # what the policy sees: env_spec with the observation history stacked
    config_hash: str  # names the trial (with suite, task, method, seed, budget)

    @property
    def from_scratch(self) -> bool:
        return getattr(self.cfg, "init", "pretrained") == "scratch"

    @property
    def pretrain_seed(self) -> int:
        """The seed behaviour cloning fits this trial's start with: its own seed's, or seed 0's for every
        seed with `policy.shared_start`."""
        seed = 0 if self.settings.pretrain.shared_start else self.spec.seed
        return derive_seed(self.spec.suite, self.spec.task, seed, "pretrain")

    @property
    def bc_steps(self) -> int:
        """The gradient steps of this trial's behaviour cloning (its family's recipe, else the budget's)."""
        return self.settings.pretrain.bc_steps(self.method_cls.policy_family, self.budget.pretrain_steps)

    def pretrain_args(self, device: str = "cpu") -> tuple:
        """The arguments of `bench.pretrain.pretrain` (and `pretrained_entry`) for this trial's shared
        pretrained policy: (suite, task, policy-facing spec, family, settings, steps, demos, seed, device)."""
        return (self.suite, self.spec.task, self.policy_spec, self.method_cls.policy_family, self.settings,
                self.bc_steps, self.budget.demo_episodes, self.pretrain_seed, device)


def _hash(method_cls, cfg, settings: PolicySettings, budget: Budget, env_spec: EnvSpec) -> str:
    fields_ = asdict(cfg)
    for new, old in method_cls.hash_aliases.items():
        fields_[old] = fields_.pop(new)
    for name, default in method_cls.later_defaults.items():
        if fields_.get(name) == default:
            del fields_[name]
    budget_fields = asdict(budget)
    if not budget.final_eval_episodes:  # added later: at its default it leaves earlier hashes as they were
        del budget_fields["final_eval_episodes"]
    return stable_hash({"method": fields_, "policy": settings.as_key(method_cls.policy_family),
                        "budget": budget_fields, "spec": asdict(env_spec)})


def resolve_trial(spec: TrialSpec) -> TrialPlan:
    """Resolve a spec into its TrialPlan: budget, method config, policy settings, specs and hash."""
    suite = SUITES.get(spec.suite)()
    method_cls = METHODS.get(spec.method)
    budget = resolve_budget(suite, spec.budget, dict(spec.overrides))
    m_over, p_over = split_overrides(dict(spec.overrides), spec.method)
    cfg = resolve_config(method_cls, suite, budget, m_over)
    if getattr(cfg, "init", "pretrained") == "scratch":
        p_over = {**method_cls.scratch_policy, **p_over}
    settings = policy_settings(suite, spec.task, p_over)
    env_spec = settings.chunk.apply(suite.spec(spec.task))
    return TrialPlan(spec, suite, method_cls, budget, cfg, settings, env_spec, stacked_spec(env_spec),
                     _hash(method_cls, cfg, settings, budget, env_spec))


def trial_config(spec: TrialSpec):
    """-> (suite, method class, budget, config, policy settings) of `resolve_trial(spec)`."""
    p = resolve_trial(spec)
    return p.suite, p.method_cls, p.budget, p.cfg, p.settings


def config_hash(spec: TrialSpec) -> str:
    return resolve_trial(spec).config_hash


def validate_spec(spec: TrialSpec) -> None:
    """Raise UserError for a spec that cannot run (checked when the grid is built)."""
    suite = SUITES.get(spec.suite)()
    suite.resolve_tasks(spec.task)
    m_over, p_over = split_overrides(dict(spec.overrides), spec.method)
    method_cls = METHODS.get(spec.method)
    cfg = resolve_config(method_cls, suite, resolve_budget(suite, spec.budget, dict(spec.overrides)), m_over)
    check_ranges(spec.method, cfg, method_cls.config_ranges)
    for name, allowed in method_cls.config_choices.items():
        if getattr(cfg, name) not in allowed:
            raise UserError(f"{spec.method}: {name}={getattr(cfg, name)!r} is not one of {', '.join(allowed)}; "
                            f"set it with --set {spec.method}.{name}=<one of them>")
    settings = policy_settings(suite, spec.task, p_over)
    for part in fields(settings):  # the families', the pretraining's and the chunk's settings
        sub = getattr(settings, part.name)
        check_ranges("policy", sub, getattr(sub, "RANGES", {}))
    on_cpu = spec.device == "cpu" or (spec.device == "auto" and not torch.cuda.is_available())
    if settings.diffusion.precision == "bf16" and method_cls.policy_family == "diffusion" and on_cpu:
        from bench.numerics import bf16_native

        native, why = bf16_native()
        if not native:
            raise UserError(f"--set policy.precision=bf16 runs slower than fp32 here: {why}; use fp32 on this machine")
    if method_cls.needs_group_resets and not suite.supports_group_resets:
        raise UserError(f"method {spec.method!r} needs identical-state group resets, which suite {spec.suite!r} lacks")
    if settings.pretrain.demos:
        from bench.pretrain import check_demo_file

        check_demo_file(suite, spec.task, settings.pretrain)
