"""`robosuite`: Panda manipulation (robosuite 1.5, OSC_POSE delta control, 20 Hz) from low-dim state.

- Observation: `object-state` + `robot0_proprio-state`, flattened (Lift 60, Stack 73, PickPlaceCan 64).
  Action 7 in [-1, 1]: end-effector position delta (1 = 5 cm), rotation delta, gripper (+1 closes).
- Horizons (kept modest: robosuite steps at ~150/s per core): Lift 100, Stack 200, PickPlaceCan 200;
  the scripted expert needs about a third of that. The horizon end is a truncation.
- Every env is built with the same constructor seed (Lift samples its cube size at model load), with
  hard_reset=False; state id s -> the generator state of default_rng(s) written into env.rng in place,
  then reset() (bitwise identical initial states).
- Success: env._check_success() at any step; the dense shaped reward (reward_shaping=True) is the
  fine-tuning reward.
- Demos: a scripted proportional end-effector expert (above object -> descend -> close -> lift
  [-> above target -> lower -> release -> retreat]) that also holds the initial gripper orientation,
  with N(0, 0.2^2) noise on every action dimension, clipped to [-1, 1]; it re-grasps after a miss.
  A demo ends 5 steps after its first success (or at the horizon). 100 demos per task at `quick`,
  the budget's own above it, 10 at `smoke`.
- Mixed-quality demos: on the tasks in WORSE_OPERATOR, a share of the episodes comes from a worse
  operator (robomimic's proficient and worse operators): the same expert stopping short, carrying the
  object only part of the way from where it started to its target before lowering and releasing it.
  Such an episode does not succeed; a policy that averages the two operators stops short too.
- Building one env compiles the MuJoCo model (~3-4 s): the smoke budget uses few envs.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from bench import (
    Budget,
    EnvSpec,
    GymChunkVecEnv,
    Suite,
    mj_restore,
    mj_state,
    noisy_expert_episode,
    object_state,
    preserved_global_rng,
    register_suite,
    restore_object,
    worse_operator,
)

# task: (observation dim, horizon)
TASKS = {"Lift": (60, 100), "Stack": (73, 200), "PickPlaceCan": (64, 200)}
BUILD_SEED = 0  # constructor seed of every env (fixes model-load randomness such as Lift's cube size)
NOISE_STD = 0.2  # 1 = 5 cm: with 0.3 the expert misses grasps (Lift ~85%, PickPlaceCan ~40%)
SUCCESS_TAIL = 5
# Demonstrations per task: 100 at `quick` (the least a converged start needs; DPPO pretrains on
# 100-300), the budget's own above it, 10 at `smoke`. (Measured with early-stopped BC: 10 scripted
# demos gave Lift 31%, PickPlaceCan 62%, Stack 6%; 200 gave ~100%.)
QUICK_DEMOS, SMOKE_DEMOS = 100, 10
# task -> (share of demos by the worse operator, the fraction of the way it stops short); Lift has no target
# (Stack: cube A released 40% short still lands on cube B often enough to count, 70% short never did)
WORSE_OPERATOR: dict[str, tuple[float, float]] = {"PickPlaceCan": (0.5, 0.4), "Stack": (0.5, 0.7)}
GAIN, ROT_GAIN = 20.0, 2.0  # proportional gains: position error (m) -> action, axis-angle (rad) -> action
# Snapshots walk robosuite's own objects, not its MuJoCo bindings (saved through mj_state instead).
_WALK_INCLUDE, _WALK_EXCLUDE = ("robosuite.", "suites.robosuite"), ("robosuite.utils.binding_utils",)


# robomimic's names of the parts of _flat's observation, in its order: robomimic calls object-state
# "object"; robot0_proprio-state is these robot0_* keys concatenated (robosuite 1.5's order)
ROBOMIMIC_OBS_KEYS = ("object", "robot0_joint_pos", "robot0_joint_pos_cos", "robot0_joint_pos_sin", "robot0_joint_vel",
                      "robot0_joint_acc", "robot0_eef_pos", "robot0_eef_quat", "robot0_eef_quat_site",
                      "robot0_gripper_qpos", "robot0_gripper_qvel")


def _flat(obs: dict) -> np.ndarray:
    return np.concatenate([obs["object-state"], obs["robot0_proprio-state"]]).astype(np.float64)


class RobosuiteGym:
    """Gymnasium-style step/reset over a robosuite env (old 4-tuple API); info['success'] per step."""

    metadata: dict = {"render_modes": []}

    def __init__(self, task: str, horizon: int):
        import robosuite

        self.env = robosuite.make(
            task, robots="Panda", has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
            reward_shaping=True, control_freq=20, horizon=horizon, hard_reset=False, seed=BUILD_SEED)
        self.raw: dict = {}

    def reset_to(self, state_id: int) -> np.ndarray:
        self.env.rng.bit_generator.state = np.random.default_rng(state_id).bit_generator.state
        self.raw = self.env.reset()
        return _flat(self.raw)

    def reset(self, seed: int | None = None, options=None):
        return self.reset_to(int(np.random.default_rng(seed).integers(2**31 - 1))), {}

    def step(self, action):
        self.raw, r, done, info = self.env.step(np.asarray(action, dtype=np.float64))
        info = {**info, "success": bool(self.env._check_success())}
        return _flat(self.raw), float(r), False, bool(done), info

    def get_snapshot(self) -> dict:
        """Plain-data snapshot: the MuJoCo state, and the plain attributes of this wrapper (`raw`),
        the env (timestep, done, cur_time, rng, observation cache), its robots, controllers (goals,
        references), gripper models (current_action), history buffers, placement sampler and
        observables (sampling timers, last observed values)."""
        sim = self.env.sim
        return {"objects": object_state(self, _WALK_INCLUDE, _WALK_EXCLUDE),
                "mj": mj_state(sim.model._model, sim.data._data)}

    def set_snapshot(self, snap: dict) -> None:
        """Inverse of get_snapshot into a wrapper built (and reset) the same way."""
        sim = self.env.sim
        restore_object(self, snap["objects"])
        mj_restore(sim.model._model, sim.data._data, snap["mj"])

    def close(self):
        self.env.close()


class ScriptedExpert:
    """Phase machine over privileged state (object and target positions from the simulator)."""

    def __init__(self, task: str, env, shortfall: float = 0.0):
        self.task, self.env, self.shortfall = task, env, shortfall  # shortfall > 0: the worse operator
        self.phase, self.timer, self.quat0, self.z_lift, self.start = "above", 0, None, 0.0, None

    def _positions(self, raw: dict):
        if self.task == "Lift":
            return raw["cube_pos"], None
        if self.task == "Stack":
            obj, target = raw["cubeA_pos"], raw["cubeB_pos"] + np.array([0.0, 0.0, 0.05])
        else:
            obj = raw["Can_pos"]
            target = self.env.target_bin_placements[self.env.object_id] + np.array([0.0, 0.0, 0.1])
        if not self.shortfall:
            return obj, target
        if self.start is None:
            self.start = obj.copy()
        aim = self.start + (1.0 - self.shortfall) * (target - self.start)
        return obj, np.array([aim[0], aim[1], target[2]])  # short in the plane, at the target's height

    def act(self, raw: dict) -> np.ndarray:
        import robosuite.utils.transform_utils as T

        eef, quat = raw["robot0_eef_pos"], raw["robot0_eef_quat"]
        if self.quat0 is None:
            self.quat0 = quat.copy()
        obj, target = self._positions(raw)
        self.timer += 1
        grip, goal = -1.0, eef
        gap = raw["robot0_gripper_qpos"][0] - raw["robot0_gripper_qpos"][1]
        if self.phase in ("lift", "carry", "lower") and (gap < 0.01 or np.linalg.norm(obj - eef) > 0.04):
            self.phase, self.timer = "above", 0  # missed or dropped it: open and try again
        if self.phase == "above":
            goal = obj + np.array([0.0, 0.0, 0.08])
            if (np.linalg.norm((goal - eef)[:2]) < 0.02 and abs(goal[2] - eef[2]) < 0.03) or self.timer >= 30:
                self.phase, self.timer = "descend", 0
        if self.phase == "descend":  # the can's centre is lower than the fingers reach over the bin floor
            goal = obj + np.array([0.0, 0.0, 0.01 if self.task == "PickPlaceCan" else -0.005])
            if np.linalg.norm((goal - eef)[:2]) > 0.02:  # centre over the object before going down
                goal[2] = max(goal[2], eef[2])
            if (np.linalg.norm((goal - eef)[:2]) < 0.02 and abs(goal[2] - eef[2]) < 0.01) or self.timer >= 20:
                self.phase, self.timer = "close", 0
        if self.phase == "close":
            goal, grip = obj, 1.0
            if self.timer >= 8:
                self.phase = "lift"
                self.z_lift = eef[2] + (0.15 if target is None else max(target[2] + 0.08 - obj[2], 0.1))
        if self.phase == "lift":
            grip = 1.0
            goal = np.array([eef[0], eef[1], self.z_lift])
            if target is not None and eef[2] > self.z_lift - 0.02:
                self.phase = "carry"
        if self.phase == "carry":  # move the object (not the hand) above the target
            grip = 1.0
            goal = eef + (target + np.array([0.0, 0.0, 0.06]) - obj)
            if np.linalg.norm((target - obj)[:2]) < (0.01 if self.task == "Stack" else 0.03):
                self.phase, self.timer = "lower", 0
        if self.phase == "lower":
            grip = 1.0
            goal = eef + (target - obj)
            if np.linalg.norm(target - obj) < 0.01 or self.timer >= 15:
                self.phase, self.timer = "release", 0
        if self.phase == "release":
            goal = eef
            if self.timer >= 6:
                self.phase = "retreat"
        if self.phase == "retreat":
            goal = np.array([eef[0], eef[1], eef[2] + 0.1])
        err = T.quat2axisangle(T.quat_multiply(self.quat0, T.quat_inverse(quat)))
        return np.clip(np.concatenate([GAIN * (goal - eef), ROT_GAIN * err, [grip]]), -1.0, 1.0)


@register_suite("robosuite")
class RobosuiteSuite(Suite):
    tasks = tuple(TASKS)
    # where the shared pretrained policy leaves room (docs/results/pretrained-scores.md): Lift starts at 94-100%
    default_tasks = ("PickPlaceCan", "Stack")
    preset_family = "manipulation"
    eval_rule = ("one episode per fixed state id (Lift 100, Stack/PickPlaceCan 200 steps); "
                 "success = env._check_success() at any step")
    max_eval_envs = 8
    requires = (("robosuite", "diffrl-bench[robosuite]"),)

    def spec(self, task):
        obs_dim, horizon = TASKS[task]
        # Positions in metres, quaternions, joint cos/sin: [-1, 1] (identity) is used only without demos.
        return EnvSpec(task, obs_dim, 7, horizon, horizon_steps=4, act_steps=4, score="success",
                       obs_low=(-1.0,) * obs_dim, obs_high=(1.0,) * obs_dim)

    # 100/200-step episodes: a group iteration of 4 x 4 episodes is at most 3.2k env steps
    budget_overrides = {
        "quick": {"eval_episodes": 50, "demo_episodes": QUICK_DEMOS,
                  "rollout": {"n_envs": 16, "n_steps": 32, "n_groups": 4, "group_size": 4}},
        "standard": {"eval_episodes": 50,
                     "rollout": {"n_envs": 40, "n_steps": 100, "n_groups": 8, "group_size": 8}},
    }

    def budget(self, budget: Budget) -> Budget:
        if budget.name != "smoke":
            return super().budget(budget)
        # Few envs (each costs a model compile) and one iteration of 4 envs x 16 chunks.
        rollout = {**budget.rollout, "n_envs": 4, "n_steps": 16, "n_groups": 2, "group_size": 2}
        return replace(budget, env_steps=256, eval_every=256, eval_episodes=4, demo_episodes=SMOKE_DEMOS,
                       rollout=rollout)

    def make_env(self, task, n_envs, seed):
        self.check_available()
        with _quiet():
            envs = [RobosuiteGym(task, TASKS[task][1]) for _ in range(n_envs)]
        return GymChunkVecEnv(envs, self.spec(task), seed, lambda env, s: env.reset_to(s),
                              snapshot_fn=lambda env: env.get_snapshot(),
                              restore_fn=lambda env, snap: env.set_snapshot(snap))

    def robomimic_obs_keys(self, task):
        return ROBOMIMIC_OBS_KEYS

    def demo_provenance(self, task):
        prov = {"expert": "scripted proportional end-effector controller", "gains": [GAIN, ROT_GAIN],
                "action_noise_std": NOISE_STD, "clip": [-1, 1], "horizon": TASKS[task][1],
                "success_tail": SUCCESS_TAIL, "build_seed": BUILD_SEED,
                "states": "env.rng state of default_rng(id), ids from default_rng(seed)"}
        if task in WORSE_OPERATOR:  # (absent otherwise: proficient-only demos keep their cache keys)
            prov["worse_operator"] = worse_operator(*WORSE_OPERATOR[task], "object start + (1 - shortfall) "
                                                    "(target - object start) in x and y, at the target's height")
        return prov

    def demos(self, task, n_episodes, seed):
        self.check_available()
        horizon = TASKS[task][1]
        with preserved_global_rng(), _quiet():
            env = RobosuiteGym(task, horizon)
            rng = np.random.default_rng(seed)
            share, shortfall = WORSE_OPERATOR.get(task, (0.0, 0.0))
            n_worse = round(share * n_episodes)
            out = []
            for i, state_id in enumerate(rng.integers(0, 2**31 - 1, n_episodes)):
                obs = env.reset_to(int(state_id))
                # acts on the simulator's state, not the observation
                expert = ScriptedExpert(task, env.env, shortfall if i < n_worse else 0.0)
                out.append(noisy_expert_episode(obs, env.step, lambda _obs, ex=expert: ex.act(env.raw), rng, NOISE_STD,
                                                horizon, SUCCESS_TAIL))
            env.close()
        return out


def _quiet():
    """robosuite logs controller loading at INFO for every env built."""
    import contextlib
    import logging

    import robosuite  # noqa: F401 - its import configures the logger; lower the level afterwards

    @contextlib.contextmanager
    def ctx():
        log = logging.getLogger("robosuite_logs")
        level = log.level
        log.setLevel(logging.WARNING)
        try:
            yield
        finally:
            log.setLevel(level)

    return ctx()
