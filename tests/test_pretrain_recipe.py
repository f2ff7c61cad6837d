"""Behaviour cloning runs a fixed recipe: every budgeted step, DPPO's warm-up and EMA, no early stopping
by default; a convergence curve's snapshot at step s is exactly the start a trial of s steps gets."""

import math
from dataclasses import replace

import pytest
import torch

from bench.overrides import resolve_trial
from bench.pretrain import PretrainConfig, bc_curve, bc_lr, pretrain, weights_sha256
from bench.spec import TrialSpec


def test_the_learning_rate_warms_up_then_stays_or_decays():
    cfg = PretrainConfig(lr=1e-3, lr_min=1e-4, warmup_steps=10)
    assert bc_lr(cfg, 0, 100) == pytest.approx(1e-4) and bc_lr(cfg, 5, 100) == pytest.approx(5.5e-4)
    assert bc_lr(cfg, 10, 100) == bc_lr(cfg, 99, 100) == bc_lr(cfg, 10, 10**6) == 1e-3  # independent of length
    cos = replace(cfg, lr_schedule="cosine")
    assert bc_lr(cos, 10, 100) == pytest.approx(1e-3) and bc_lr(cos, 100, 100) == pytest.approx(1e-4)
    assert bc_lr(cos, 55, 100) == pytest.approx(1e-4 + 0.5 * 9e-4 * (1 + math.cos(math.pi * 0.5)))


def _args(steps, **pretrain_sets):
    sets = {"policy.ema_start": "50", **{f"policy.{k}": str(v) for k, v in pretrain_sets.items()}}
    sets = tuple(sorted(sets.items()))
    args = list(resolve_trial(TrialSpec("toy", "reach", "grpo", 0, "smoke", sets)).pretrain_args())
    args[5] = steps
    return args


def test_every_budgeted_step_runs_even_with_a_held_out_split(tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFRL_BENCH_CACHE", str(tmp_path))
    _, _, info, _ = pretrain(*_args(240, holdout=0.2, check_every=20, patience=1))
    assert info["bc_steps"] == info["kept_step"] == 240 and not info["stopped_early"]
    assert math.isfinite(info["heldout_loss"])  # measured and reported, never used to stop


def test_a_curve_snapshot_is_the_start_of_a_trial_of_that_many_steps(tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFRL_BENCH_CACHE", str(tmp_path))
    snaps = {}
    bc_curve(*_args(240)[:8], every=120, score=lambda step, ema, norm: snaps.setdefault(step, weights_sha256(ema)))
    assert sorted(snaps) == [120, 240]
    for steps in (120, 240):
        policy, _, info, _ = pretrain(*_args(steps))
        assert weights_sha256(policy) == snaps[steps] == info["weights_sha256"]


def test_the_ema_copies_the_weights_until_ema_start(tmp_path, monkeypatch):
    """Before ema_start the EMA is the weights themselves (DPPO resets it to the model until epoch 20)."""
    monkeypatch.setenv("DIFFRL_BENCH_CACHE", str(tmp_path))
    seen = []

    def score(step, ema, norm):
        seen.append([p.detach().clone() for p in ema.parameters()])

    bc_curve(*_args(60)[:8], every=30, score=score)
    policy, _, _, _ = pretrain(*_args(30, ema=0.5))  # the decay is irrelevant before ema_start (50)
    assert all(torch.equal(a, b) for a, b in zip(seen[0], policy.parameters()))


def _plan(method="grpo", seed=0, **sets):
    over = tuple(sorted((f"policy.{k}", str(v)) for k, v in sets.items()))
    return resolve_trial(TrialSpec("toy", "reach", method, seed, "smoke", over))


def test_each_family_runs_its_own_recipe_length_and_the_rest_keep_the_budgets():
    budget = _plan().budget.pretrain_steps
    sets = {"diffusion_bc_steps": 700}
    assert _plan("grpo", **sets).pretrain_args()[5] == 700  # a diffusion method
    assert _plan("gaussian_ppo", **sets).pretrain_args()[5] == budget  # another family: unchanged
    assert _plan("reinflow", flow_bc_steps=500).pretrain_args()[5] == 500
    # another family's length leaves a trial's name (its config hash) as it was
    assert _plan("gaussian_ppo", **sets).config_hash == _plan("gaussian_ppo").config_hash
    assert _plan("grpo", **sets).config_hash != _plan("grpo").config_hash
    from bench.overrides import variant_label  # and the report names only the family it lengthens

    assert variant_label(_plan("gaussian_ppo", **sets).spec) == ""
    assert variant_label(_plan("grpo", **sets).spec) == "policy.diffusion_bc_steps=700"


def test_the_recipe_length_is_the_steps_run(tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFRL_BENCH_CACHE", str(tmp_path))
    _, _, info, _ = pretrain(*_plan(diffusion_bc_steps=130, ema_start=50).pretrain_args())
    assert info["bc_steps"] == info["kept_step"] == 130


def test_a_shared_start_is_seed_0s_cached_start_for_every_seed(tmp_path, monkeypatch):
    from bench.pretrain import pretrained_entry

    monkeypatch.setenv("DIFFRL_BENCH_CACHE", str(tmp_path))
    own = [pretrained_entry(*_plan(seed=s).pretrain_args())[0] for s in (0, 1)]
    shared = [pretrained_entry(*_plan(seed=s, shared_start="true").pretrain_args())[0] for s in (0, 1, 2)]
    assert own[0] != own[1]  # by default each seed fits its own start
    assert shared == [own[0]] * 3  # shared: every seed's entry is seed 0's own, one build for all
    assert _plan(seed=1, shared_start="true").config_hash != _plan(seed=1).config_hash  # rows tell them apart
    a, _, _, _ = pretrain(*_plan(seed=1, shared_start="true", ema_start=50).pretrain_args())
    b, _, _, _ = pretrain(*_plan(seed=0, ema_start=50).pretrain_args())
    assert weights_sha256(a) == weights_sha256(b)


def test_a_recipe_length_outside_its_range_is_one_line():
    from bench.errors import UserError
    from bench.overrides import validate_spec

    with pytest.raises(UserError, match=r"diffusion_bc_steps=-5 is outside its range"):
        validate_spec(TrialSpec("toy", "reach", "grpo", 0, "smoke", (("policy.diffusion_bc_steps", "-5"),)))
