"""Seeds, stable hashes, `--set` parsing and conversion, and the order in which presets apply."""

from __future__ import annotations

import hashlib
import json
import math
import random
import subprocess
import sys
from dataclasses import asdict, dataclass
from typing import Literal, Optional

import numpy as np
import pytest
import torch

from bench.config import BUDGETS, Budget, apply_overrides, get_budget, parse_sets, stable_hash
from bench.errors import UserError
from bench.overrides import config_hash, resolve_config, split_overrides, trial_config
from bench.pretrain import PolicySettings
from bench.registry import METHODS, SUITES
from bench.seeding import derive_seed, seed_everything
from bench.trial import TrialSpec

# ---------------------------------------------------------------------------------------------
# seeds


def _reference_seed(*parts) -> int:
    """derive_seed's documented rule, computed here without bench: SHA-256 of the parts' reprs
    joined by the unit separator, first 4 bytes little-endian, top bit cleared."""
    digest = hashlib.sha256("\x1f".join(repr(p) for p in parts).encode("utf-8")).digest()
    return int.from_bytes(digest[:4], "little") % 2**31


PARTS = [("toy", "bandit", "dppo", 0, "torch"), ("gym", "hopper", 3, "env"), ("x",), (), (0,), ("0",),
         ("metaworld", "door-open", 9, "eval-noise", 4)]


@pytest.mark.parametrize("parts", PARTS)
def test_derive_seed_matches_hashlib(parts):
    seed = derive_seed(*parts)
    assert seed == _reference_seed(*parts)
    assert 0 <= seed < 2**31


def test_derive_seed_distinguishes_parts():
    assert derive_seed(0) != derive_seed("0")  # reprs differ
    assert derive_seed("ab", "c") != derive_seed("a", "bc")  # the separator matters
    seeds = {derive_seed("toy", "reach", s, "env") for s in range(200)}
    assert len(seeds) == 200


def test_derive_seed_independent_of_python_hash_seed():
    code = f"from bench.seeding import derive_seed; print([derive_seed(*p) for p in {PARTS!r}])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONHASHSEED": "12345", "PATH": ""}).stdout
    assert json.loads(out) == [_reference_seed(*p) for p in PARTS] == [derive_seed(*p) for p in PARTS]


def test_seed_everything_reproduces_all_rngs():
    def draw():
        gen = seed_everything(1234)
        return random.random(), np.random.rand(), torch.rand(3), torch.rand(3, generator=gen)

    a, b = draw(), draw()
    assert a[0] == b[0] and a[1] == b[1] and torch.equal(a[2], b[2]) and torch.equal(a[3], b[3])
    ref = torch.rand(3, generator=torch.Generator().manual_seed(1234))
    assert torch.equal(a[3], ref)


# ---------------------------------------------------------------------------------------------
# stable hashes


def test_stable_hash_key_order_independent():
    a = {"x": 1, "y": {"p": [1, 2], "q": "s"}, "z": 0.5}
    b = {"z": 0.5, "y": {"q": "s", "p": [1, 2]}, "x": 1}
    assert stable_hash(a) == stable_hash(b)
    expected = hashlib.sha256(json.dumps(a, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:12]
    assert stable_hash(a) == expected
    assert stable_hash({**a, "z": 0.25}) != stable_hash(a)
    assert stable_hash({"y": {"p": [2, 1], "q": "s"}, "x": 1, "z": 0.5}) != stable_hash(a)  # lists keep order
    assert len(stable_hash(a, n=20)) == 20


@dataclass(frozen=True)
class Cfg:
    i: int = 1
    f: float = 1.0
    b: bool = False
    t: tuple[int, ...] = (1,)
    tf: tuple[float, float] = (0.0, 1.0)
    o: float | None = None
    oo: Optional[int] = 3  # noqa: UP045 - typing.Optional must convert too
    lit: Literal["x", "y"] = "x"
    s: str = "a"


def test_stable_hash_dataclass_equals_its_dict():
    assert stable_hash(Cfg()) == stable_hash(asdict(Cfg()))
    assert stable_hash(Cfg()) != stable_hash(Cfg(i=2))


# ---------------------------------------------------------------------------------------------
# --set parsing and conversion


@pytest.mark.parametrize("key, text, expected", [
    ("i", "42", 42), ("i", "-3", -3),
    ("f", "3e-4", 3e-4), ("f", "2", 2.0),
    ("b", "true", True), ("b", "1", True), ("b", "YES", True), ("b", "on", True),
    ("b", "false", False), ("b", "0", False), ("b", "No", False), ("b", "off", False),
    ("t", "(64,64)", (64, 64)), ("t", "64, 32,16", (64, 32, 16)), ("t", "[7]", (7,)), ("t", "5", (5,)),
    ("tf", "-1.5,2", (-1.5, 2.0)),
    ("o", "none", None), ("o", "null", None), ("o", "0.5", 0.5),
    ("oo", "None", None), ("oo", "7", 7),
    ("lit", "y", "y"),
    ("s", "hello", "hello"),
])
def test_set_converts_to_field_type(key, text, expected):
    out = apply_overrides(Cfg(), {key: text})
    value = getattr(out, key)
    assert value == expected and type(value) is type(expected)
    if isinstance(value, tuple):
        assert all(type(v) is type(e) for v, e in zip(value, expected))


@pytest.mark.parametrize("key, text", [("i", "1.5"), ("i", "abc"), ("f", "fast"), ("b", "maybe"), ("lit", "z"),
                                       ("t", "1,a"), ("oo", "x")])
def test_set_rejects_bad_values(key, text):
    with pytest.raises(UserError) as err:
        apply_overrides(Cfg(), {key: text})
    bad = text.split(",")[-1]  # a tuple names its offending element
    assert f"--set {key}={bad}" in str(err.value)


def test_set_literal_lists_accepted_values():
    with pytest.raises(UserError, match="accepted values are x, y"):
        apply_overrides(Cfg(), {"lit": "z"})


def test_non_string_values_pass_through():
    assert apply_overrides(Cfg(), {"i": 5, "t": (2, 3)}) == Cfg(i=5, t=(2, 3))


def test_parse_sets():
    assert parse_sets(["a.b=1", " c = x ", "k=a=b"]) == {"a.b": "1", "c": "x", "k": "a=b"}
    assert parse_sets([]) == {}


@pytest.mark.parametrize("item", ["foo", "=1", "k=", " =x", "k= ", ""])
def test_parse_sets_malformed(item):
    with pytest.raises(UserError, match="malformed --set"):
        parse_sets([item])


def test_unknown_key_strict_and_lenient():
    with pytest.raises(UserError) as err:
        apply_overrides(Cfg(), {"lti": "x"}, prefix="m.")
    msg = str(err.value)
    assert "'m.lti'" in msg and "did you mean 'lit'" in msg and "accepted: b, f, i, lit" in msg
    assert apply_overrides(Cfg(), {"nope": "1"}, strict=False) == Cfg()


def test_policy_settings_overrides():
    s = PolicySettings().with_overrides({"lr": "5e-4", "std_init": "0.3"})
    assert s.pretrain.lr == 5e-4 and s.gaussian.std_init == 0.3
    assert s.diffusion == PolicySettings().diffusion
    with pytest.raises(UserError, match="unknown policy setting 'lrr'"):
        PolicySettings().with_overrides({"lrr": "1"})


def test_get_budget():
    assert get_budget("smoke") is BUDGETS["smoke"]
    with pytest.raises(UserError, match="smoke, quick, standard, paper"):
        get_budget("smok")
    steps = [b.env_steps for b in BUDGETS.values()]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)


# ---------------------------------------------------------------------------------------------
# preset resolution order: defaults -> family preset -> suite preset -> budget rollout -> init:* -> user


@dataclass(frozen=True)
class FakeCfg:
    init: Literal["pretrained", "scratch"] = "pretrained"
    a: int = 0  # defaults only
    b: int = 0  # family preset
    c: int = 0  # family preset, then suite-name preset
    n_envs: int = 1  # family preset, then budget rollout
    update_epochs: int = 1  # budget rollout, then init:scratch preset
    clip: float = 0.1  # init:scratch preset, then user


class FakeMethod:
    name = "fake"
    Config = FakeCfg
    rollout_fields = ("n_envs", "update_epochs", "batch_size")  # batch_size is declared but the budget lacks it
    presets = {"fam": {"b": 2, "c": 2, "n_envs": 2}, "fakesuite": {"c": 3},
               "init:scratch": {"update_epochs": 5, "clip": 0.5}}


class FakeSuite:
    preset_family, name = "fam", "fakesuite"


FAKE_BUDGET = Budget("fake", 10, 5, 1, 1, 1, 1, {"n_envs": 4, "update_epochs": 3, "not_a_field": 9})


def test_resolution_defaults_presets_budget():
    cfg = resolve_config(FakeMethod, FakeSuite(), FAKE_BUDGET, {})
    assert cfg == FakeCfg(a=0, b=2, c=3, n_envs=4, update_epochs=3, clip=0.1)


def test_resolution_init_preset_after_budget():
    cfg = resolve_config(FakeMethod, FakeSuite(), FAKE_BUDGET, {"init": "scratch"})
    assert cfg == FakeCfg(init="scratch", b=2, c=3, n_envs=4, update_epochs=5, clip=0.5)


def test_resolution_user_last():
    over = {"init": "scratch", "clip": "0.7", "n_envs": "6", "update_epochs": "9", "a": "1"}
    cfg = resolve_config(FakeMethod, FakeSuite(), FAKE_BUDGET, over)
    assert cfg == FakeCfg(init="scratch", a=1, b=2, c=3, n_envs=6, update_epochs=9, clip=0.7)


def test_resolution_unknown_user_key():
    assert resolve_config(FakeMethod, FakeSuite(), FAKE_BUDGET, {"zzz": "1"}) == \
        resolve_config(FakeMethod, FakeSuite(), FAKE_BUDGET, {})
    with pytest.raises(UserError, match="'fake.zzz'"):
        resolve_config(FakeMethod, FakeSuite(), FAKE_BUDGET, {"zzz": "1"}, strict=True)


def test_resolution_real_method_scratch():
    """gaussian_ppo with --set init=scratch on toy smoke: the init preset beats the budget's rollout
    fields it names, the budget beats the defaults elsewhere."""
    cls = METHODS.get("gaussian_ppo")
    scratch, rollout = cls.presets["init:scratch"], BUDGETS["smoke"].rollout
    _, _, _, cfg, _ = trial_config(TrialSpec("toy", "bandit", "gaussian_ppo", 0, "smoke", (("init", "scratch"),)))
    for k, v in scratch.items():
        assert getattr(cfg, k) == v, k
    for k, v in rollout.items():
        if hasattr(cfg, k) and k not in scratch:
            assert getattr(cfg, k) == v, k
    _, _, _, plain, _ = trial_config(TrialSpec("toy", "bandit", "gaussian_ppo", 0, "smoke"))
    assert plain.update_epochs == rollout["update_epochs"] and plain.clip == cls.Config().clip


def test_split_overrides():
    over = {"clip": "1", "gaussian_ppo.gamma": "0.9", "dppo.gamma": "0.8", "policy.lr": "1e-3"}
    mine, pol = split_overrides(over, "gaussian_ppo")
    assert mine == {"clip": "1", "gamma": "0.9"} and pol == {"lr": "1e-3"}


def test_config_hash_tracks_effective_config():
    base = TrialSpec("toy", "reach", "gaussian_ppo", 0, "smoke")
    n_envs = BUDGETS["smoke"].rollout["n_envs"]
    same = TrialSpec("toy", "reach", "gaussian_ppo", 0, "smoke", (("n_envs", str(n_envs)),))
    other = TrialSpec("toy", "reach", "gaussian_ppo", 0, "smoke", (("n_envs", str(n_envs + 1)),))
    policy = TrialSpec("toy", "reach", "gaussian_ppo", 0, "smoke", (("policy.lr", "5e-4"),))
    assert config_hash(base) == config_hash(same)  # the budget already set it: same effective config
    assert len({config_hash(base), config_hash(other), config_hash(policy)}) == 3
    assert config_hash(base) == config_hash(TrialSpec("toy", "reach", "gaussian_ppo", 1, "smoke"))
    assert config_hash(base) != config_hash(TrialSpec("toy", "reach", "gaussian_ppo", 0, "quick"))
    assert "toy" in SUITES.names()


def test_later_added_settings_at_default_leave_hashes_unchanged():
    """policy.precision was added after results were published: at its default it is not hashed (cache
    keys and config hashes of existing results stay valid); set to bf16 it is."""
    from bench.trial import TrialSpec, config_hash

    base = TrialSpec("toy", "reach", "dppo", 0, "smoke")
    assert "precision" not in PolicySettings().as_key()["diffusion"]
    assert config_hash(base) == config_hash(TrialSpec("toy", "reach", "dppo", 0, "smoke",
                                                      (("policy.precision", "fp32"),)))
    bf16 = TrialSpec("toy", "reach", "dppo", 0, "smoke", (("policy.precision", "bf16"),))
    assert config_hash(bf16) != config_hash(base)
    assert PolicySettings().with_overrides({"precision": "bf16"}).as_key()["diffusion"]["precision"] == "bf16"


def test_renamed_config_fields_keep_their_published_hash():
    """DLPO's demonstration weight was published as `beta`; with hash_aliases its trials keep their ids."""
    from bench.overrides import config_hash, trial_config
    from bench.trial import TrialSpec

    spec = TrialSpec("toy", "bandit", "dlpo", 0, "quick")
    suite, method_cls, budget, cfg, settings = trial_config(spec)
    assert method_cls.hash_aliases == {"demo_coef": "beta"} and not hasattr(cfg, "beta")
    fields_ = asdict(cfg)
    fields_["beta"] = fields_.pop("demo_coef")
    for name in method_cls.later_defaults:  # options added after publication (at their defaults here)
        fields_.pop(name)
    published = stable_hash({"method": fields_, "policy": settings.as_key("diffusion"), "budget": asdict(budget),
                             "spec": asdict(settings.chunk.apply(suite.spec("bandit")))})
    assert config_hash(spec) == published
    other = TrialSpec("toy", "bandit", "dlpo", 0, "quick", (("demo_coef", "0.5"),))
    assert config_hash(other) != published


def test_options_added_later_leave_the_hash_of_trials_that_do_not_use_them():
    from bench.overrides import config_hash, trial_config
    from bench.trial import TrialSpec

    spec = TrialSpec("toy", "reach", "fpo", 0, "quick")
    suite, method_cls, budget, cfg, settings = trial_config(spec)
    fields_ = {k: v for k, v in asdict(cfg).items() if k not in method_cls.later_defaults}
    before = stable_hash({"method": fields_, "policy": settings.as_key("flow"), "budget": asdict(budget),
                          "spec": asdict(settings.chunk.apply(suite.spec("reach")))})
    assert config_hash(spec) == before  # the hash FPO's trials had before the FPO++ options existed
    assert config_hash(TrialSpec("toy", "reach", "fpo", 0, "quick", (("loss_clamp", "20"),))) != before


def test_a_budget_sets_only_the_rollout_fields_a_plugins_config_declares():
    """A plug-in written against `Method` alone (the base declares the step-collector rollout fields)
    whose config has n_envs and n_steps but no batch_size or update_epochs runs under every budget."""
    from bench.method import Method

    @dataclass(frozen=True)
    class PlainCfg:
        n_envs: int = 2
        n_steps: int = 8
        lr: float = 1e-3
        gamma: float = 0.99
        std_init: float = 0.1

    class Plain(Method):
        name = "plain"
        Config = PlainCfg

        def train_iteration(self):
            return {}

    budget = Budget("fake", 10, 5, 1, 1, 1, 1, {"n_envs": 4, "n_steps": 3, "batch_size": 64, "update_epochs": 2})
    assert set(Method.rollout_fields) >= {"batch_size", "update_epochs"}
    assert resolve_config(Plain, FakeSuite(), budget, {}) == PlainCfg(n_envs=4, n_steps=3)


@pytest.mark.parametrize("setting, needle", [
    ("dppo.gamma=2", "gamma=2.0 is outside its range (0, 1]"), ("actor_lr=nan", "actor_lr=nan is not a finite"),
    ("actor_lr=inf", "not a finite"), ("actor_lr=-1", "actor_lr=-1.0 is outside"), ("actor_lr=1e308", "outside"),
    ("critic_dims=-5,0", "every width must be a positive integer"), ("n_envs=-1", "n_envs=-1 is outside"),
    ("batch_size=0", "batch_size=0 is outside"), ("policy.denoising_steps=-3", "policy: denoising_steps=-3"),
    ("budget.env_steps=99999999999999999999", "budget.env_steps"), ("dppo.clip=-0.1", "clip=-0.1 is outside"),
])
def test_an_out_of_range_value_is_refused_before_any_work(setting, needle, tmp_path, capfd):
    """Ranges by convention (bench.ranges) and the budget's bounds: one line, exit 2, nothing created, at
    once, also with --dry-run (which once printed -16 steps per iteration, or never ended)."""
    from bench.cli import main

    for extra in ([], ["--dry-run"]):
        rc = main(["run", "--suite", "toy", "--methods", "dppo", "--budget", "smoke", "--set", setting,
                   "--results", str(tmp_path / "r"), *extra])
        err = capfd.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and needle in err[0], err
        assert not (tmp_path / "r").exists()


def test_seeds_and_reps_have_upper_bounds(tmp_path, capfd):
    from bench.cli import main

    assert main(["run", "--suite", "toy", "--methods", "dppo", "--seeds", "1000000000", "--dry-run"]) == 2
    assert "at most 1,000" in capfd.readouterr().err
    (tmp_path / "r").mkdir()
    assert main(["report", "--results", str(tmp_path / "r"), "--reps", "99999999999"]) == 2
    assert "at most 1,000,000" in capfd.readouterr().err


def test_every_method_default_and_preset_is_inside_its_ranges():
    from bench.overrides import resolve_budget, resolve_config
    from bench.ranges import check_ranges
    from bench.registry import METHODS, SUITES

    for suite_name in SUITES.names():
        suite = SUITES.get(suite_name)()
        for m in METHODS.names():
            cls = METHODS.get(m)
            check_ranges(m, resolve_config(cls, suite, resolve_budget(suite, "quick", {}), {}), cls.config_ranges)


def _outside(low: float, high: float, open_low: bool, integer: bool) -> list:
    """Values just outside [low, high] (or (low, high]) of a field's kind."""
    below = low if open_low else (low - 1 if integer else low - 1e-6 * max(1.0, abs(low)))
    out = [int(below) if integer else below]
    if math.isfinite(high):
        out.append(int(high) + 1 if integer else high * (1 + 1e-6) + 1e-12)
    return out


def test_every_ranged_field_of_every_method_and_policy_refuses_values_outside_its_range():
    """Generated from the declared ranges and the conventions: each field's value just below its low end
    and just above its high end is refused by the validator (one line naming the field)."""
    from dataclasses import fields, replace

    from bench.errors import UserError
    from bench.pretrain import PolicySettings
    from bench.ranges import check_ranges, field_range
    from bench.registry import METHODS

    owners = [(m, METHODS.get(m).Config(), METHODS.get(m).config_ranges) for m in METHODS.names()]
    settings = PolicySettings()
    owners += [("policy", getattr(settings, f.name), {}) for f in fields(settings)]
    checked = 0
    for owner, cfg, declared in owners:
        for f in fields(cfg):
            default = getattr(cfg, f.name)
            if isinstance(default, bool) or not isinstance(default, int | float):
                continue
            rule = field_range(f.name, default, declared)
            if rule is None:
                continue
            for bad in _outside(*rule, integer=isinstance(default, int)):
                with pytest.raises(UserError, match=f"{f.name}="):
                    check_ranges(owner, replace(cfg, **{f.name: bad}), declared)
                checked += 1
    assert checked > 100, checked
