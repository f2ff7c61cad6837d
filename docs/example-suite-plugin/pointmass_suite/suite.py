"""A MuJoCo point mass on a plane that must reach a goal: the smallest complete suite, written only
against `from bench import ...`.

Observation (6): position (2), velocity (2), goal (2). Action (2): motor forces in [-1, 1]. Reward: minus
the distance to the goal; success: within 3 cm. Episodes last 60 steps. A state id fixes the goal and
the start, so envs reset with one id start bitwise identical (what group methods and the harness's
fixed evaluation states need). Demonstrations: a PD controller toward the goal plus Gaussian noise.
"""

from __future__ import annotations

import numpy as np

from bench import EnvSpec, Episode, GymChunkVecEnv, Suite, mj_restore, mj_state, noisy_expert_episode, register_suite

XML = """
<mujoco model="pointmass">
  <option timestep="0.02"/>
  <worldbody>
    <body name="point">
      <joint name="x" type="slide" axis="1 0 0" damping="2"/>
      <joint name="y" type="slide" axis="0 1 0" damping="2"/>
      <geom type="sphere" size="0.02" mass="0.2"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="x" ctrlrange="-1 1"/>
    <motor joint="y" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""
EPISODE, GOAL_RADIUS = 60, 0.03


class PointMass:
    """One env with the gymnasium API that GymChunkVecEnv uses: step(action) -> (obs, reward,
    terminated, truncated, info with "success") and close()."""

    def __init__(self):
        import mujoco

        self.mujoco = mujoco
        self.model = mujoco.MjModel.from_xml_string(XML)
        self.data = mujoco.MjData(self.model)
        self.goal = np.zeros(2)

    def reset_to(self, state_id: int) -> np.ndarray:
        rng = np.random.default_rng(state_id)
        self.mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = rng.uniform(-0.05, 0.05, 2)
        self.goal = rng.uniform(-0.3, 0.3, 2)
        self.mujoco.mj_forward(self.model, self.data)
        return self.obs()

    def obs(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.data.qvel, self.goal])

    def step(self, action):
        self.data.ctrl[:] = np.clip(action, -1, 1)
        self.mujoco.mj_step(self.model, self.data)
        dist = float(np.linalg.norm(self.data.qpos - self.goal))
        return self.obs(), -dist, False, False, {"success": dist < GOAL_RADIUS}

    def close(self) -> None:
        pass


def expert_action(obs: np.ndarray) -> np.ndarray:
    """PD control toward the goal: (6,) observation -> (2,) action."""
    pos, vel, goal = obs[:2], obs[2:4], obs[4:]
    return np.clip(8.0 * (goal - pos) - 1.5 * vel, -1, 1)


@register_suite("pointmass")
class PointMassSuite(Suite):
    name = "pointmass"
    tasks = ("reach",)
    default_tasks = ("reach",)
    preset_family = "toy"  # method presets for small, fast tasks
    eval_rule = "success: within 3 cm of the goal at any step of a 60-step episode"

    def spec(self, task):
        return EnvSpec(task, obs_dim=6, act_dim=2, max_episode_steps=EPISODE, horizon_steps=4, act_steps=4,
                       score="success")

    def make_env(self, task, n_envs, seed):
        return GymChunkVecEnv([PointMass() for _ in range(n_envs)], self.spec(task), seed,
                              reset_to=lambda env, state_id: env.reset_to(state_id),
                              snapshot_fn=lambda env: {"goal": env.goal.copy(), "mj": mj_state(env.model, env.data)},
                              restore_fn=self._restore)

    @staticmethod
    def _restore(env, snap):
        env.goal = np.array(snap["goal"])
        mj_restore(env.model, env.data, snap["mj"])

    def demo_provenance(self, task):
        return {"expert": "PD toward the goal", "action_noise": 0.3}

    def demos(self, task, n_episodes, seed) -> list[Episode]:
        rng, env = np.random.default_rng(seed), PointMass()
        return [noisy_expert_episode(env.reset_to(10**6 + seed * n_episodes + i), env.step, expert_action, rng,
                                     0.3, EPISODE, success_tail=5) for i in range(n_episodes)]
