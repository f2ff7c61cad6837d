"""The real simulator suites: identical-state resets, chunk stepping, deterministic demos and one
end-to-end smoke trial each. Every test builds few envs; the whole file runs in a few minutes."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from bench.config import get_budget
from bench.registry import SUITES
from bench.trial import TrialSpec, run_trial

pytestmark = pytest.mark.slow

CASES = {"metaworld": "reach-v3", "robosuite": "Lift", "gym": "hopper"}


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """The demo cache is the session's fresh one (conftest): demos and the gym smoke expert are built."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _suite(name):
    suite = SUITES.get(name)()
    try:
        suite.check_available()
    except Exception as exc:  # an optional simulator that is not installed
        pytest.skip(str(exc))
    suite.budget(get_budget("smoke"))  # gym: the tiny smoke expert
    return suite


def _random_chunks(env, rng):
    spec = env.spec
    return rng.uniform(-1, 1, (env.num_envs, spec.act_steps, spec.act_dim))


@pytest.mark.parametrize("name", list(CASES))
def test_identical_state_resets(name):
    suite, task = _suite(name), CASES[name]
    env = suite.make_env(task, 2, seed=1)
    try:
        first = env.reset(np.array([7, 7]))
        assert first.shape == (2, suite.spec(task).obs_dim)
        assert np.array_equal(first[0], first[1])  # bitwise, although the envs' own seeds differ
        rng = np.random.default_rng(0)
        for _ in range(3):
            env.step_chunk(_random_chunks(env, rng))
        again = env.reset(np.array([8, 7]))  # after stepping: the same state again; another id differs
        assert np.array_equal(again[1], first[0])
        assert not np.array_equal(again[0], first[0])
    finally:
        env.close()


def _expert_chunk(name, task, env, obs):
    """The suite's own expert, each action repeated over the chunk (None: no expert to drive)."""
    if name == "metaworld":
        from metaworld.policies import ENV_POLICY_MAP

        if not hasattr(env, "_test_expert"):
            env._test_expert = ENV_POLICY_MAP[task]()
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
            a = np.stack([np.clip(env._test_expert.get_action(o), -1, 1) for o in obs])
    elif name == "robosuite":
        from suites.robosuite import ScriptedExpert

        if not hasattr(env, "_test_expert"):
            env._test_expert = [ScriptedExpert(task, e.env) for e in env.envs]
        a = np.stack([x.act(e.raw) for x, e in zip(env._test_expert, env.envs)])
    else:
        return None
    return np.repeat(a[:, None], env.spec.act_steps, axis=1)


@pytest.mark.parametrize("name", list(CASES))
def test_step_chunk_reports_success_and_episode_end(name):
    suite, task = _suite(name), CASES[name]
    spec = suite.spec(task)
    env = suite.make_env(task, 1, seed=2)
    rng = np.random.default_rng(1)
    try:
        obs = env.reset(np.array([3]))
        succeeded, steps = False, 0
        for _ in range(spec.max_episode_steps // spec.act_steps + 1):
            chunk = _expert_chunk(name, task, env, obs)
            res = env.step_chunk(_random_chunks(env, rng) if chunk is None else chunk)
            assert res.obs.shape == res.final_obs.shape == (1, spec.obs_dim)
            assert np.isfinite(res.reward).all() and 1 <= res.steps[0] <= spec.act_steps
            steps += int(res.steps[0])
            succeeded |= bool(res.success[0])
            if res.terminated[0] or res.truncated[0]:
                assert not (res.terminated[0] and res.truncated[0])
                assert res.truncated[0] == (steps == spec.max_episode_steps)  # these suites never
                assert not np.array_equal(res.obs, res.final_obs)  # terminate at the limit: reset
                break
            obs = res.obs
        else:
            pytest.fail("no episode end within the horizon")
        if spec.score == "success":
            assert succeeded, "the scripted expert should succeed from state 3"
    finally:
        env.close()


@pytest.mark.parametrize("name", list(CASES))
def test_demos_are_deterministic(name):
    suite, task = _suite(name), CASES[name]
    a, b = suite.demos(task, 2, seed=5), suite.demos(task, 2, seed=5)
    c = suite.demos(task, 1, seed=6)
    spec = suite.spec(task)
    assert len(a) == 2
    for x, y in zip(a, b):
        assert np.array_equal(x.observations, y.observations) and np.array_equal(x.actions, y.actions)
        assert np.array_equal(x.rewards, y.rewards) and x.success == y.success
        assert x.observations.shape == (len(x), spec.obs_dim) and x.actions.shape == (len(x), spec.act_dim)
        assert np.abs(x.actions).max() <= 1.0 and len(x) <= spec.max_episode_steps
    assert not np.array_equal(a[0].actions[:5], c[0].actions[:5])
    assert suite.demo_provenance(task)  # part of the demo cache key


@pytest.mark.parametrize("name", list(CASES))
def test_evaluation_states_are_disjoint_from_training_and_demonstration_states(name):
    """Every evaluation starts where no demonstration or training episode did: the ids the harness
    evaluates from lie above every id training draws, and no evaluation initial observation is one of
    the demonstrations' or of the training env's (Meta-World: no held-out goal is a training goal)."""
    from bench.evaluation import Evaluator, eval_state_ids
    from bench.pretrain import get_demos
    from bench.suite import EVAL_STATE_BASE

    suite, task = _suite(name), CASES[name]
    spec = suite.spec(task)
    ids = eval_state_ids(name, task, 20)
    assert ids.min() >= EVAL_STATE_BASE
    demos, _ = get_demos(suite, task, 10)
    train_env = suite.make_env(task, 1, seed=3)
    ev = Evaluator(suite, task, spec, 20, seed=0)
    ev.close()
    assert np.array_equal(ev.state_ids, ids)
    eval_env = suite.make_eval_env(task, 1, seed=4)  # the env the Evaluator evaluates on
    try:
        train_starts = [train_env.reset(np.array([k]))[0] for k in range(50)] + [ep.observations[0] for ep in demos]
        fresh = train_env.reset()[0]  # a fresh reset draws its own id below EVAL_STATE_BASE
        eval_starts, goals = [], []  # goals: Meta-World's (target position, task's rand_vec) per start
        for k in ids:
            eval_starts.append(eval_env.reset(np.array([k]))[0])
            if name == "metaworld":
                env = eval_env.envs[0].unwrapped
                goals.append((env._target_pos.copy(), env._last_rand_vec.tolist()))
    finally:
        train_env.close(), eval_env.close()
    train = np.stack(train_starts + [fresh])
    for obs in eval_starts:
        assert np.abs(train - obs).max(axis=1).min() > 1e-6  # not one training state
    if name == "metaworld":  # every evaluation shows its goal (observation 36:39), and it is a held-out one
        import pickle

        from suites.metaworld import _test_tasks

        held_out = [pickle.loads(t.data)["rand_vec"].tolist() for t in _test_tasks(task)]  # our own records
        train_goals, eval_goals = np.round(train[:, 36:39], 6), np.round(np.stack(eval_starts)[:, 36:39], 6)
        assert not {tuple(g) for g in train_goals} & {tuple(g) for g in eval_goals}
        assert (np.abs(eval_goals).sum(axis=1) > 0).all()  # not hidden (ML1's own tasks zero it)
        for obs, (target, rand_vec) in zip(eval_starts, goals):
            assert np.allclose(obs[36:39], target) and rand_vec in held_out


@pytest.mark.parametrize("name", list(CASES))
def test_smoke_trial_end_to_end(name):
    _suite(name)
    result = run_trial(TrialSpec(name, CASES[name], "gaussian_ppo", 0, "smoke"))
    assert result.ok, result.error
    records = result.records
    assert len(records) >= 2 and records[-1]["env_steps"] > 0
    for r in records:
        assert np.isfinite(r["normalized_score"]) and 0.0 <= r["success_rate"] <= 1.0


@pytest.mark.parametrize("task", ["pick-place-v3", "push-v3"])
def test_metaworld_vectorized_contacts_leave_trajectories_bit_identical(task):
    """The vectorized `touching_object` must give Meta-World's own rewards, observations and infos
    bit for bit: the same noisy expert trajectory with Meta-World's loop and with ours."""
    pytest.importorskip("metaworld")
    from metaworld.policies import ENV_POLICY_MAP

    from suites import metaworld as mw

    def trajectory(fast: bool) -> list:
        mw.use_fast_contacts(fast)
        env, tasks, rng = mw._make(task, 0), mw._train_tasks(task), np.random.default_rng(1)
        expert, out = ENV_POLICY_MAP[task](), []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for state_id in range(3):
                obs = mw.reset_to(env, tasks, state_id)
                for _ in range(300):
                    a = np.clip(expert.get_action(obs) + rng.normal(0, 0.3, 4), -1, 1)
                    obs, r, _, _, info = env.step(a)
                    touching = env.unwrapped.touching_main_object
                    out.append((obs.tobytes(), r, info["success"], info["grasp_reward"], touching))
        env.close()
        return out

    loop, fast = trajectory(False), trajectory(True)
    mw.use_fast_contacts(True)
    assert 0 < sum(step[4] for step in loop) < len(loop), "both contact outcomes must occur"
    assert loop == fast


def test_metaworld_worse_operator_stops_short_while_observations_show_the_goal():
    """Mixed-quality demos: on push the first half of the episodes come from the expert stopping short. Its
    puck ends near the point WORSE_OPERATOR's shortfall of the way back from the goal, not at the goal,
    while every observation shows the true goal; the other half is the plain expert."""
    from suites.metaworld import GOAL, OBJECT, WORSE_OPERATOR

    suite, task = _suite("metaworld"), "push-v3"
    share, shortfall = WORSE_OPERATOR[task]
    assert suite.demo_provenance(task)["worse_operator"]["share"] == share
    worse, good = suite.demos(task, 2, seed=0)
    goal, start = worse.observations[0, GOAL], worse.observations[0, OBJECT]
    assert np.allclose(worse.observations[:, GOAL], goal)  # the true goal, in view throughout
    aim = start + (1 - shortfall) * (goal - start)
    puck = worse.observations[-1, OBJECT]
    assert np.linalg.norm(puck - aim) < 0.5 * np.linalg.norm(puck - goal)
    assert not worse.success and good.success
    assert "worse_operator" not in suite.demo_provenance("reach-v3")  # an expert-only task keeps its key
