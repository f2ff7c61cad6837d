"""The fair protocol: training episodes run across evaluation points, kill/resume from a mid-trial
checkpoint is bit-exact (training envs snapshotted), and the budget caps every method alike."""

from __future__ import annotations

import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

import bench.trial as trial_mod
from bench.config import BUDGETS
from bench.data import Normalizer, noisy_expert_episode
from bench.groups import budget_plan
from bench.rollout import StepCollector, evaluate
from bench.spec import TIMING_COLUMNS
from bench.suite import ChunkStep, ChunkVecEnv, EnvSpec, GymChunkVecEnv
from bench.trial import TrialSpec, checkpoint_path, config_hash, run_trial


def _without_timing(records):
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in records]


def _run_and_resume(spec: TrialSpec, tmp_path, monkeypatch, at_eval: int = 2):
    """Run `spec` uninterrupted (checkpointing), then again from the checkpoint it took after
    evaluation `at_eval` (as if killed there). -> (uninterrupted result, resumed result)."""
    original = trial_mod.save_checkpoint
    mid = tmp_path / "mid.pt"

    def keep_mid(path, method, ctx, records, *rest):
        original(path, method, ctx, records, *rest)
        if len(records) == at_eval:
            shutil.copy(path, mid)

    monkeypatch.setattr(trial_mod, "save_checkpoint", keep_mid)
    full = run_trial(spec)
    assert full.ok, full.error
    assert mid.exists() and len(full.records) > at_eval
    shutil.copy(mid, checkpoint_path(spec, config_hash(spec)))
    resumed = run_trial(spec)
    assert resumed.ok, resumed.error
    assert resumed.resumed_at is not None
    return full, resumed


CASES = [("toy", "reach", "gaussian_ppo"), ("toy", "reach", "dppo"), ("toy", "reach", "ncdpo"),
         ("toy", "reach", "grpo"),
         pytest.param("gym", "hopper", "gaussian_ppo", marks=pytest.mark.slow),
         pytest.param("gym", "hopper", "dppo", marks=pytest.mark.slow)]


@pytest.mark.parametrize("suite,task,method", CASES)
def test_resume_from_mid_trial_checkpoint_is_bit_exact(suite, task, method, tmp_path, monkeypatch):
    spec = TrialSpec(suite, task, method, 0, "smoke", checkpoint_dir=str(tmp_path / "ckpt"))
    full, resumed = _run_and_resume(spec, tmp_path, monkeypatch)
    assert _without_timing(resumed.records) == _without_timing(full.records)
    assert full.meta["resume_exact"] and resumed.meta["resume_exact"]


def test_env_without_snapshot_restarts_episodes_and_says_so(tmp_path, monkeypatch):
    """A suite that cannot snapshot restarts training episodes on resume; the row records it."""
    monkeypatch.setattr("suites.toy.ToyVecEnv.get_state", lambda self: None)
    spec = TrialSpec("toy", "reach", "gaussian_ppo", 0, "smoke", checkpoint_dir=str(tmp_path / "ckpt"))
    full, resumed = _run_and_resume(spec, tmp_path, monkeypatch)
    assert full.meta["resume_exact"] and not resumed.meta["resume_exact"]
    # group methods reset every env to given states each iteration: still exact
    spec = TrialSpec("toy", "reach", "grpo", 0, "smoke", checkpoint_dir=str(tmp_path / "ckpt2"))
    full, resumed = _run_and_resume(spec, tmp_path, monkeypatch)
    assert resumed.meta["resume_exact"]
    assert _without_timing(resumed.records) == _without_timing(full.records)


@pytest.mark.slow
def test_gym_training_episodes_run_to_their_natural_end(monkeypatch):
    """eval_every far below the episode length (40 env steps vs 1,000): every training episode that
    ends either terminated or reached the 1,000-step limit, none is cut at an evaluation point, and
    episodes do run across evaluation points."""
    smoke = BUDGETS["smoke"]
    monkeypatch.setitem(BUDGETS, "smoke", replace(smoke, env_steps=4_000, eval_every=40, eval_episodes=3,
                                                  rollout={**smoke.rollout, "n_envs": 2, "n_steps": 5}))
    restarts, ended = [], []
    orig_restart, orig_step = StepCollector.restart, GymChunkVecEnv.step_chunk

    def count_restart(self):
        restarts.append(self)
        orig_restart(self)

    def track(self, actions, active=None):
        t_before = self._t.copy()
        out = orig_step(self, actions, active)
        if self.num_envs == 2:  # the training env (the evaluation env has 3)
            for i in np.flatnonzero(out.terminated | out.truncated):
                ended.append((int(t_before[i] + out.steps[i]), bool(out.terminated[i])))
        return out

    monkeypatch.setattr(StepCollector, "restart", count_restart)
    monkeypatch.setattr(GymChunkVecEnv, "step_chunk", track)
    result = run_trial(TrialSpec("gym", "hopper", "gaussian_ppo", 0, "smoke"))
    assert result.ok, result.error
    assert len(result.records) > 50  # evaluated every 40 env steps
    assert len(restarts) == 2  # once when the collector is built, once when fine-tuning starts
    assert ended, "no training episode ended"
    assert all(term or length == 1000 for length, term in ended)
    assert max(length for length, _ in ended) > 40  # episodes ran across evaluation points


def test_budget_plan_ends_within_one_vector_step():
    G, L, Ta = 8, 500, 1
    assert budget_plan(10**6, 8, G, L, Ta) == (8, None)
    assert budget_plan(8_000, 8, G, L, Ta) == (2, None)
    n, cap = budget_plan(1_234, 8, G, L, Ta)
    assert n == 1 and G * cap * Ta <= 1_234 + G * Ta and G * cap * Ta >= 1_234


class _WalkEnv(ChunkVecEnv):
    """1-D walk: success once x > 0.3; episodes always run 20 steps (success does not end them)."""

    def __init__(self, n):
        self.num_envs, self.spec = n, EnvSpec("walk", 1, 1, 20, horizon_steps=2, act_steps=2)
        self.x, self.t = np.zeros(n), np.zeros(n, np.int64)

    def reset(self, state_ids=None):
        self.x = np.array([np.random.default_rng(int(s)).uniform(-0.2, 0.2) for s in state_ids])
        self.t[:] = 0
        return self.x[:, None].copy()

    def step_chunk(self, actions):
        n = self.num_envs
        out = ChunkStep(np.zeros((n, 1)), np.zeros(n), np.zeros(n, bool), np.zeros(n, bool), np.zeros((n, 1)),
                        np.zeros(n, bool), np.zeros(n, np.int64))
        for k in range(actions.shape[1]):
            self.x += 0.1 * actions[:, k, 0]
            self.t += 1
            out.steps += 1
            out.reward += -np.abs(self.x)
            out.success |= self.x > 0.3
        out.truncated[:] = self.t >= 20
        out.final_obs[:, 0] = self.x
        out.obs[:, 0] = self.x
        return out


class _FallEnv:
    """A gymnasium-style env: a 1-D walk that terminates once |x| > 0.5, succeeds once x > 0.3, and is cut
    at 30 steps: episodes end at different steps, by termination, success or the time limit."""

    def __init__(self):
        self.x, self.calls = 0.0, 0

    def reset_to(self, state_id):
        self.x = float(np.random.default_rng(state_id).uniform(-0.3, 0.3))
        return np.array([self.x, 0.0])

    def step(self, a):
        self.calls += 1
        self.x += 0.2 * float(a[0])
        return np.array([self.x, 1.0]), -abs(self.x), abs(self.x) > 0.5, False, {"success": self.x > 0.3}

    def close(self):
        pass


def _fall_env(n):
    from bench.suite import wrap_env

    spec = EnvSpec("fall", 2, 1, 30, horizon_steps=3, act_steps=3, cond_steps=2, score="success")
    envs = [_FallEnv() for _ in range(n)]
    return wrap_env(GymChunkVecEnv(envs, spec, 0, lambda env, s: env.reset_to(s)), spec), envs


@pytest.mark.parametrize("end_on_success", [False, True])
def test_ended_evaluation_episodes_are_not_simulated_and_nothing_else_changes(end_on_success):
    """Evaluation stops stepping envs whose episode ended (their steps were masked out): the same
    returns, successes, lengths and counted env steps bit for bit, and only the counted steps simulated."""
    from bench.rollout import collect_episodes

    norm = Normalizer.from_bounds((-1.0, -1.0), (1.0, 1.0), 1).tile(2)  # two stacked observations
    ids, gen = np.arange(8) + 50, torch.Generator()

    def act(obs):
        return torch.randn(obs.shape[0], 3, 1, generator=gen) + 0.4 * obs[:, :1, None]

    got = {}
    for skip in (False, True):
        env, envs = _fall_env(8)
        gen.manual_seed(3)
        b = collect_episodes(env, norm, lambda o: (act(o), {}), ids, keep=False, end_on_success=end_on_success,
                             skip_ended=skip)
        got[skip] = (b.returns, b.successes, b.lengths, b.env_steps, sum(e.calls for e in envs))
    (r0, s0, l0, n0, sim0), (r1, s1, l1, n1, sim1) = got[False], got[True]
    assert np.array_equal(r0, r1) and np.array_equal(s0, s1) and np.array_equal(l0, l1) and np.array_equal(n0, n1)
    assert len(set(l0.tolist())) > 1 and sim1 == n1.sum() < sim0  # episodes ended apart; fewer simulated
    env, envs = _fall_env(4)
    gen.manual_seed(3)
    _, _, counted = evaluate(env, norm, act, ids, end_on_success=end_on_success)
    assert sum(e.calls for e in envs) == counted  # the harness's evaluation skips ended envs
    from bench.perf import _count_chunk_steps  # bench perf's counting wrapper passes the mask on

    env, envs = _fall_env(8)
    chunks = _count_chunk_steps(env)
    gen.manual_seed(3)
    b = collect_episodes(env, norm, lambda o: (act(o), {}), ids, keep=False, end_on_success=end_on_success,
                         skip_ended=True)
    assert chunks[0] == b.lengths.max() and sum(e.calls for e in envs) == b.env_steps.sum()


def test_ending_evaluation_episodes_at_first_success_keeps_every_success():
    """Same states, same noise: ending episodes at their first success changes no success, only the
    env steps spent."""
    norm = Normalizer.from_bounds((-1.0,), (1.0,), 1)
    ids = np.arange(40) + 123
    gen = torch.Generator()

    def act(obs):
        return torch.randn(obs.shape[0], 2, 1, generator=gen)

    runs = {}
    for end in (False, True):
        gen.manual_seed(7)
        runs[end] = evaluate(_WalkEnv(8), norm, act, ids, end_on_success=end)
    (_, s0, n0), (_, s1, n1) = runs[False], runs[True]
    assert 0 < s0.mean() < 1 and np.array_equal(s0, s1)
    assert n1 < n0 == 40 * 20


def test_demonstrations_end_a_success_tail_after_the_first_success_with_clipped_noisy_actions():
    """The obs before each action is recorded; noise is drawn per step from the given generator; the
    episode keeps `success_tail` steps after its first success, or runs to the horizon without one."""
    def run(success_at, horizon=20):
        t = {"n": 0}

        def step(a):
            t["n"] += 1
            return np.full(3, float(t["n"])), 1.0, False, False, {"success": t["n"] - 1 >= success_at}

        return noisy_expert_episode(np.zeros(3), step, lambda obs: np.full(2, 0.9), np.random.default_rng(0),
                                    0.5, horizon, success_tail=3)

    ep = run(success_at=4)
    assert ep.success and not ep.terminated and len(ep) == 4 + 3 + 1
    assert np.array_equal(ep.observations[:, 0], np.arange(8.0))
    noise = np.random.default_rng(0).normal(0.0, 0.5, (8, 2))
    assert np.array_equal(ep.actions, np.clip(0.9 + noise, -1.0, 1.0)) and ep.actions.max() == 1.0
    miss = run(success_at=99)
    assert not miss.success and len(miss) == 20 and miss.rewards.sum() == 20


def test_corrupt_cache_entries_are_rebuilt_with_the_same_bits(tmp_path, monkeypatch, capfd):
    """A truncated demonstration file and a truncated pretrained checkpoint: the trial still succeeds,
    with the same records as from an intact cache; each entry is moved aside, rebuilt and reported."""
    monkeypatch.setenv("DIFFRL_BENCH_CACHE", str(tmp_path))
    spec = TrialSpec("toy", "reach", "dppo", 0, "smoke")
    intact = run_trial(spec)
    assert intact.ok, intact.error
    demos = next(tmp_path.glob("demos/**/*.npz"))
    ckpt = next(tmp_path.glob("policies/**/*.pt"))
    demo_bytes, ckpt_bytes = demos.read_bytes(), ckpt.read_bytes()
    demos.write_bytes(demo_bytes[: len(demo_bytes) // 2])
    ckpt.write_bytes(ckpt_bytes[: len(ckpt_bytes) // 3])
    capfd.readouterr()
    healed = run_trial(spec)
    err = capfd.readouterr().err
    assert healed.ok, healed.error
    assert _without_timing(healed.records) == _without_timing(intact.records)
    assert demos.read_bytes() == demo_bytes and ckpt.read_bytes() == ckpt_bytes  # rebuilt bit for bit
    warnings = [line for line in err.splitlines() if line.startswith("bench: warning:")]
    assert len(warnings) == 2 and all("moved to" in w and "rebuilt" in w for w in warnings)
    assert len(list(tmp_path.glob("demos/**/*.corrupt-*"))) == 1
    # a flipped byte that still unzips is caught by the recorded content hash
    flipped = bytearray(demo_bytes)
    flipped[len(flipped) // 2] ^= 0xFF
    demos.write_bytes(bytes(flipped))
    assert run_trial(spec).ok and demos.read_bytes() == demo_bytes


def test_a_damaged_gym_expert_is_moved_aside_and_retrained_to_the_same_weights(tmp_path, monkeypatch, capfd):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from suites.gym import GymSuite, expert

    monkeypatch.setenv("DIFFRL_BENCH_CACHE", str(tmp_path))
    suite = GymSuite()
    suite.smoke = True  # the tiny 4,096-step expert
    recipe = suite.recipe("hopper")
    path, _ = expert("hopper", recipe)
    weights = PPO.load(path, device="cpu").policy.state_dict()
    demos = suite.demos("hopper", 2, 0)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # truncated
    capfd.readouterr()
    healed, _ = expert("hopper", recipe)
    assert "warning: the cached Hopper-v5 expert is damaged" in capfd.readouterr().err
    assert list((tmp_path / "experts" / "gym" / "hopper").glob("*.corrupt-*"))
    again = PPO.load(healed, device="cpu").policy.state_dict()
    assert set(again) == set(weights) and all(torch.equal(weights[k], again[k]) for k in weights)
    for a, b in zip(demos, suite.demos("hopper", 2, 0)):
        assert np.array_equal(a.observations, b.observations) and np.array_equal(a.actions, b.actions)


@pytest.mark.parametrize("method", ["gaussian_ppo", "grpo"])
def test_build_method_iterations_reproduce_the_trials_curve(method):
    """A method from build_method (diagnostics: scripts/update_size.py, bench perf) trains exactly as the
    trial does: the same first-iteration metrics, continuing rollouts included."""
    spec = TrialSpec("toy", "reach", method, 0, "smoke")
    curve = run_trial(spec).curve
    m, ctx = trial_mod.build_method(spec)
    metrics = [m.train_iteration() for _ in range(2)]
    ctx.env.close()
    for row, met in zip(curve[:2], metrics, strict=True):
        assert {k: row[k] for k in met} == {k: float(v) for k, v in met.items()}
