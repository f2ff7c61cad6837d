"""`toy`: two fast, numpy-batched tasks with known structure, for unit tests and quick sweeps.

- `bandit`: a one-step contextual bandit with two reward modes (heights 1.0 and 0.5); the known
  optimum is 1.0. Demos pick the worse mode 65% of the time, so a multimodal policy starts near 0.5
  and a unimodal Gaussian BC policy averages the modes (reward ~0).
- `reach`: a 2-D point mass that must reach a goal past a round obstacle, either by a short route
  that grazes the obstacle or by a long, safe detour; touching the obstacle ends the episode.
  Sparse reward 1 at the goal. Demos mix both routes with heavy action noise (success ~60%).
"""

from __future__ import annotations

import numpy as np

from bench import ChunkStep, ChunkVecEnv, EnvSpec, Episode, Suite, register_suite

OBSTACLE, RADIUS, GOAL_TOL, SPEED = np.array([0.5, 0.0]), 0.25, 0.08, 0.08
ROUTES = {"short": np.array([0.5, 0.34]), "long": np.array([0.5, -0.62])}


def bandit_modes(ctx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ctx (n, 2) -> good and bad mode centres, each (n, 2)."""
    theta = np.pi * ctx[:, 0]
    good = 0.6 * np.stack([np.cos(theta), np.sin(theta)], -1)
    return good, -good


def bandit_reward(ctx: np.ndarray, act: np.ndarray) -> np.ndarray:
    good, bad = bandit_modes(ctx)
    bump = lambda m: np.exp(-((act - m) ** 2).sum(-1) / (2 * 0.15**2))  # noqa: E731
    return bump(good) + 0.5 * bump(bad)


class ToyVecEnv(ChunkVecEnv):
    def __init__(self, task: str, env_spec: EnvSpec, n_envs: int, seed: int):
        self.task, self.spec, self.num_envs = task, env_spec, n_envs
        self._rng = np.random.default_rng(seed)
        self.obs = np.zeros((n_envs, env_spec.obs_dim))
        self.t = np.zeros(n_envs, dtype=np.int64)

    def _initial(self, rngs_or_rng, n: int) -> np.ndarray:
        if self.task == "bandit":
            return rngs_or_rng.uniform(-1, 1, size=(n, 2))
        start = rngs_or_rng.uniform(-0.05, 0.05, size=(n, 2))
        goal = np.array([1.0, 0.0]) + rngs_or_rng.uniform(-0.05, 0.05, size=(n, 2))
        return np.concatenate([start, goal], -1)

    def reset(self, state_ids=None):
        if state_ids is None:
            self.obs = self._initial(self._rng, self.num_envs)
        else:
            self.obs = np.concatenate([self._initial(np.random.default_rng([int(s), 7]), 1) for s in state_ids])
        self.t[:] = 0
        return self.obs.copy()

    def step_chunk(self, actions):
        n = self.num_envs
        out = ChunkStep(np.zeros_like(self.obs), np.zeros(n), np.zeros(n, bool), np.zeros(n, bool),
                        self.obs.copy(), np.zeros(n, bool), np.zeros(n, np.int64))
        active = np.ones(n, bool)
        for k in range(actions.shape[1]):
            a = np.clip(actions[:, k], -1.0, 1.0)
            out.steps += active
            self.t += active
            if self.task == "bandit":
                r = bandit_reward(self.obs, a)
                out.reward += r * active
                out.success |= active & (r > 0.6)
                term = active.copy()
            else:
                pos = self.obs[:, :2] + active[:, None] * SPEED * a
                pos = np.clip(pos, [-0.5, -1.0], [1.5, 1.0])
                hit = np.linalg.norm(pos - OBSTACLE, axis=-1) < RADIUS
                reached = np.linalg.norm(pos - self.obs[:, 2:], axis=-1) < GOAL_TOL
                self.obs[:, :2] = np.where(active[:, None], pos, self.obs[:, :2])
                out.reward += active * reached
                out.success |= active & reached
                term = active & (hit | reached)
            trunc = active & ~term & (self.t >= self.spec.max_episode_steps)
            out.terminated |= term
            out.truncated |= trunc
            out.final_obs[active] = self.obs[active]
            active &= ~(term | trunc)
        ended = out.terminated | out.truncated
        if ended.any():
            self.obs[ended] = self._initial(self._rng, int(ended.sum()))
            self.t[ended] = 0
        out.obs[:] = self.obs
        return out

    def get_state(self):
        """obs (n, obs_dim): position/context and goal; t (n,): steps into the episode; the RNG."""
        return {"obs": self.obs.copy(), "t": self.t.copy(), "rng": self._rng.bit_generator.state}

    def set_state(self, state):
        from bench import generator_from_state

        self.obs = np.array(state["obs"], dtype=np.float64).reshape(self.num_envs, self.spec.obs_dim)
        self.t = np.array(state["t"], dtype=np.int64).reshape(self.num_envs)
        self._rng = generator_from_state(state["rng"])


def _expert_actions(task: str, obs: np.ndarray, routes: np.ndarray, rng) -> np.ndarray:
    """Scripted mediocre expert: obs (n, d), routes (n,) bool (True = worse mode) -> actions (n, 2)."""
    if task == "bandit":
        good, bad = bandit_modes(obs)
        return np.where(routes[:, None], bad, good) + rng.normal(0, 0.1, size=good.shape)
    pos, goal = obs[:, :2], obs[:, 2:]
    way = np.where(routes[:, None], ROUTES["long"], ROUTES["short"])
    before = pos[:, 0] < way[:, 0] - 0.05
    target = np.where(before[:, None], way, goal)
    d = target - pos
    a = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-6)
    return np.clip(a + rng.normal(0, 0.45, size=a.shape), -1, 1)


@register_suite("toy")
class ToySuite(Suite):
    tasks = ("bandit", "reach")
    default_tasks = ("bandit", "reach")
    budget_overrides = {"standard": {"rollout": {"n_envs": 40, "n_steps": 100, "n_groups": 8, "group_size": 8}}}
    preset_family = "toy"
    eval_rule = "one episode per fixed evaluation state; bandit: return (optimum 1.0); reach: success"

    SPECS = {
        "bandit": EnvSpec("bandit", 2, 2, 1, horizon_steps=1, act_steps=1, score="return",
                          return_random=0.0, return_expert=1.0, obs_low=(-1, -1), obs_high=(1, 1)),
        "reach": EnvSpec("reach", 4, 2, 24, horizon_steps=4, act_steps=4, score="success",
                         obs_low=(-0.5, -1, 0.9, -0.1), obs_high=(1.5, 1, 1.1, 0.1)),
    }

    def spec(self, task):
        return self.SPECS[task]

    def make_env(self, task, n_envs, seed):
        return ToyVecEnv(task, self.SPECS[task], n_envs, seed)

    def demo_provenance(self, task):
        return {"expert": "scripted two-mode", "worse_mode_prob": 0.65 if task == "bandit" else 0.5,
                "action_noise": 0.1 if task == "bandit" else 0.45}

    def policy_overrides(self, task):
        return {"denoiser_dims": (256, 256, 256), "actor_dims": (256, 256, 256), "flow_dims": (256, 256, 256)}

    def demos(self, task, n_episodes, seed):
        rng = np.random.default_rng(seed)
        env = self.make_env(task, n_episodes, seed)
        obs = env.reset(np.arange(n_episodes) + 10**6 + seed)
        worse = rng.random(n_episodes) < self.demo_provenance(task)["worse_mode_prob"]
        traj_o, traj_a, traj_r = [], [], []
        alive, ended = np.ones(n_episodes, bool), np.zeros(n_episodes, int)
        success, term = np.zeros(n_episodes, bool), np.zeros(n_episodes, bool)
        final = np.zeros_like(obs)
        for t in range(self.SPECS[task].max_episode_steps):
            a = _expert_actions(task, obs, worse, rng)
            res = env.step_chunk(a[:, None])
            traj_o.append(obs), traj_a.append(np.clip(a, -1, 1)), traj_r.append(res.reward)
            done = alive & (res.terminated | res.truncated)
            ended[done], success[done], term[done] = t + 1, res.success[done], res.terminated[done]
            final[done] = res.final_obs[done]
            alive &= ~done
            obs = res.obs
            if not alive.any():
                break
        final[alive] = obs[alive]
        O, A, R = np.stack(traj_o, 1), np.stack(traj_a, 1), np.stack(traj_r, 1)
        return [Episode(O[i, :ended[i]], A[i, :ended[i]], R[i, :ended[i]], bool(term[i]), bool(success[i]), final[i])
                for i in range(n_episodes)]
