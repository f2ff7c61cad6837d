"""Typed configs: budgets, `--set key=value` overrides validated against dataclasses, stable hashes."""

from __future__ import annotations

import dataclasses
import difflib
import functools
import hashlib
import json
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any

from bench.errors import UserError


@dataclass(frozen=True)
class Budget:
    """How much every trial of a sweep may spend. Suites may scale a budget (see Suite.budget)."""

    name: str
    env_steps: int  # fine-tuning env steps per trial (equal for every method)
    eval_every: int  # env steps between evaluations (the pretrained policy is evaluated at step 0)
    eval_episodes: int  # episodes of each evaluation before the last
    demo_episodes: int
    pretrain_steps: int  # behaviour-cloning gradient steps (all run; a family may set its own: PretrainConfig)
    seeds: int  # default number of seeds
    # Rollout size applied to every method alike: each method takes the fields it declares (Method.rollout_fields).
    rollout: dict[str, int] = field(default_factory=dict)
    # episodes of the last evaluation, the one results are ranked on (0: eval_episodes). Its first eval_episodes
    # episodes are an ordinary evaluation's, the same states and noise; the rest start from further states.
    final_eval_episodes: int = 0

    @property
    def last_eval_episodes(self) -> int:
        return self.final_eval_episodes or self.eval_episodes


BUDGETS: dict[str, Budget] = {
    b.name: b
    for b in [
        Budget("smoke", 1_536, 768, 16, 40, 300, 2,
               {"n_envs": 8, "n_steps": 16, "batch_size": 256, "update_epochs": 2,
                "n_groups": 4, "group_size": 4}),
        Budget("quick", 40_000, 8_000, 64, 200, 20_000, 3,
               {"n_envs": 32, "n_steps": 32, "batch_size": 1024, "n_groups": 8, "group_size": 8}, 200),
        Budget("standard", 1_000_000, 50_000, 100, 1_000, 50_000, 5, {}, 200),
        Budget("paper", 10_000_000, 200_000, 200, 4_000, 100_000, 10, {}, 200),
    ]
}


def get_budget(name: str) -> Budget:
    if name not in BUDGETS:
        raise UserError(f"unknown budget {name!r}; accepted: {', '.join(BUDGETS)}")
    return BUDGETS[name]


def customize_budget(budget: Budget, overrides: dict[str, str]) -> Budget:
    """Apply `--set budget.FIELD=VALUE` items (keys without the prefix), typed and checked like every
    override; the name stays (a customized budget is told apart by its content hash)."""
    if "name" in overrides:
        raise UserError("--set budget.name: a budget's name is chosen with --budget; set its fields instead")
    if "rollout" in overrides:
        raise UserError("--set budget.rollout: set the rollout fields themselves, e.g. --set n_envs=16")
    out = apply_overrides(budget, overrides, prefix="budget.")
    for f in ("env_steps", "eval_every", "eval_episodes", "demo_episodes", "pretrain_steps", "seeds"):
        if not 1 <= getattr(out, f) <= BUDGET_MAX[f]:
            raise UserError(f"--set budget.{f}={getattr(out, f)}: must be a positive integer, "
                            f"at most {BUDGET_MAX[f]:,}")
    if not 0 <= out.final_eval_episodes <= BUDGET_MAX["eval_episodes"]:
        raise UserError(f"--set budget.final_eval_episodes={out.final_eval_episodes}: must be 0 (as eval_episodes) "
                        f"or a positive integer, at most {BUDGET_MAX['eval_episodes']:,}")
    return out


# the largest values a budget's fields (and --seeds) take: past them a plan or a run would not end
BUDGET_MAX = {"env_steps": 10**10, "eval_every": 10**10, "eval_episodes": 100_000, "demo_episodes": 1_000_000,
              "pretrain_steps": 10**8, "seeds": 1_000}


# ---------------------------------------------------------------------------------------------
# --set overrides


def _convert(text: str, tp: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if text.lower() in ("none", "null"):
            return None
        return _convert(text, args[0], key)
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        if text not in allowed:
            raise UserError(f"--set {key}={text}: accepted values are {', '.join(map(str, allowed))}")
        return text
    if origin in (tuple, list):
        (inner, *_) = typing.get_args(tp) or (str,)
        parts = [p for p in text.strip("()[]").split(",") if p.strip()]
        vals = [_convert(p.strip(), inner, key) for p in parts]
        return tuple(vals) if origin is tuple else vals
    try:
        if tp is bool:
            low = text.lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if tp is int:
            return int(text)
        if tp is float:
            return float(text)
        if tp is str:
            return text
    except ValueError:
        raise UserError(f"--set {key}={text}: expected a value of type {tp.__name__}") from None
    raise UserError(f"--set {key}: fields of type {tp} cannot be set from the command line")


def parse_sets(items: list[str]) -> dict[str, str]:
    """['a.b=1', 'c=x'] -> {'a.b': '1', 'c': 'x'}; a malformed item is a UserError."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise UserError(f"malformed --set {item!r}; expected KEY=VALUE, e.g. --set dppo.actor_lr=3e-4")
        out[key.strip()] = value.strip()
    return out


@functools.cache
def _type_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)  # evaluating a dataclass's annotations costs ~1 ms: once per class


def apply_overrides(cfg: Any, overrides: dict[str, Any], strict: bool = True, prefix: str = "") -> Any:
    """Return a copy of dataclass `cfg` with fields replaced. String values are converted to the
    field's declared type; other values must already have it. Unknown keys fail when `strict`."""
    hints = _type_hints(type(cfg))
    names = {f.name for f in fields(cfg)}
    changes = {}
    for key, value in overrides.items():
        if key not in names:
            if strict:
                close = difflib.get_close_matches(key, sorted(names), n=1)
                raise UserError(
                    f"unknown setting {prefix + key!r} for {type(cfg).__qualname__}; "
                    f"accepted: {', '.join(sorted(names))}" + (f" (did you mean {close[0]!r}?)" if close else "")
                )
            continue
        changes[key] = _convert(value, hints[key], prefix + key) if isinstance(value, str) else value
    return replace(cfg, **changes)


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg) if is_dataclass(cfg) else dict(cfg)


def stable_hash(obj: Any, n: int = 12) -> str:
    """Content hash of a JSON-able object (dataclasses included), independent of key order."""
    if is_dataclass(obj):
        obj = dataclasses.asdict(obj)
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:n]
