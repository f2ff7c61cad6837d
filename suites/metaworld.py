"""`metaworld`: the 50 Meta-World v3 single tasks (MT1); default tasks pick-place-v3 and push-v3.

- Observation 39 (goal observable), action 4 in [-1, 1], 500-step episodes.
- Initial states: state id k -> task k % 50 of `metaworld.ML1(name, seed=0)`, set with task sampling
  on reset switched off (bitwise identical across envs and processes). Training, group rollouts and
  demonstrations use its 50 train tasks (MT1's); every evaluation its 50 test tasks, whose object and
  goal placements no training episode sees (held-out goals).
- Success: info["success"] at any step; episodes never terminate, they are truncated at 500.
- Demos: the scripted `metaworld.policies` expert with N(0, 0.3^2) action noise, clipped to [-1, 1],
  from seeded states. A demo ends 10 steps after its first success (or at 500 steps): later steps
  only hover and would dominate the data. 100 demos per task at `quick`, the budget's own above it.
- Mixed-quality demos: on the tasks in WORSE_OPERATOR, a share of the episodes comes from a worse
  operator (robomimic's proficient and worse operators): the same expert stopping short, aiming at a
  point part of the way back from the goal toward where the object started. Their observations show the
  true goal, and they never succeed (success needs the object at the goal). A policy that averages the
  two operators stops short too; one that keeps both modes can be steered toward the good one.
"""

from __future__ import annotations

import warnings
from dataclasses import replace
from functools import cache

import numpy as np

from bench import (
    Budget,
    EnvSpec,
    GymChunkVecEnv,
    Suite,
    gym_mujoco_restore,
    gym_mujoco_snapshot,
    noisy_expert_episode,
    preserved_global_rng,
    register_suite,
    worse_operator,
)

TASKS = (
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3", "button-press-topdown-v3",
    "button-press-topdown-wall-v3", "button-press-v3", "button-press-wall-v3", "coffee-button-v3",
    "coffee-pull-v3", "coffee-push-v3", "dial-turn-v3", "disassemble-v3", "door-close-v3", "door-lock-v3",
    "door-open-v3", "door-unlock-v3", "drawer-close-v3", "drawer-open-v3", "faucet-close-v3",
    "faucet-open-v3", "hammer-v3", "hand-insert-v3", "handle-press-side-v3", "handle-press-v3",
    "handle-pull-side-v3", "handle-pull-v3", "lever-pull-v3", "peg-insert-side-v3", "peg-unplug-side-v3",
    "pick-out-of-hole-v3", "pick-place-v3", "pick-place-wall-v3", "plate-slide-back-side-v3",
    "plate-slide-back-v3", "plate-slide-side-v3", "plate-slide-v3", "push-back-v3", "push-v3",
    "push-wall-v3", "reach-v3", "reach-wall-v3", "shelf-place-v3", "soccer-v3", "stick-pull-v3",
    "stick-push-v3", "sweep-into-v3", "sweep-v3", "window-close-v3", "window-open-v3",
)
MT10 = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
        "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3")
HORIZON = 500
NOISE_STD = 0.3
SUCCESS_TAIL = 10  # demo steps kept after the first success
# Demonstrations per task: 100 at `quick` (the least a converged start needs; DPPO pretrains on
# 100-300), the budget's own above it, 10 at `smoke` (a test of the machinery only).
QUICK_DEMOS, SMOKE_DEMOS = 100, 10
OBJECT, GOAL = slice(4, 7), slice(36, 39)  # the (first) object's and the goal's positions in the observation
# task -> (share of demos by the worse operator, the fraction of the way it stops short): chosen so that every
# policy family's converged start leaves room to improve (docs/results/bc-curves.md); other tasks: the expert
WORSE_OPERATOR: dict[str, tuple[float, float]] = {
    "pick-place-v3": (0.5, 0.4),
    "push-v3": (0.5, 0.4),
}


def stopping_short(expert_action, first_obs: np.ndarray, shortfall: float):
    """The worse operator of an episode that starts at `first_obs` (39,): `expert_action` aiming at the point
    `shortfall` of the way back from the goal toward the object's starting position."""
    start = first_obs[OBJECT].copy()

    def act(obs: np.ndarray) -> np.ndarray:
        seen = obs.copy()
        seen[GOAL] = start + (1.0 - shortfall) * (obs[GOAL] - start)
        return expert_action(seen)
    return act


@cache
def _train_tasks(name: str) -> tuple:
    """The 50 fixed training tasks (object and goal placements) of ML1(`name`, seed=0), which are
    MT1(`name`, seed=0)'s; built once per process."""
    import metaworld

    return tuple(metaworld.MT1(name, seed=0).train_tasks)


@cache
def _test_tasks(name: str) -> tuple:
    """ML1(`name`, seed=0)'s 50 test tasks: placements drawn apart from the training ones, held out
    for evaluation (no demonstration or training episode starts from them). ML1 hides the goal from
    the observation (meta-RL infers it); these tasks show it, as training's MT1 tasks do."""
    import pickle

    import metaworld

    out = []
    for t in metaworld.ML1(name, seed=0).test_tasks:
        data = pickle.loads(t.data)  # Meta-World's own task record, built in this process
        out.append(metaworld._encode_task(t.env_name, {**data, "partially_observable": False}))
    return tuple(out)


def reset_to(env, tasks: tuple, state_id: int) -> np.ndarray:
    """Identical-state reset: fixed task `state_id % 50`, no task sampling on reset."""
    env.get_wrapper_attr("toggle_sample_tasks_on_reset")(False)
    env.get_wrapper_attr("set_task")(tasks[state_id % len(tasks)])
    return env.reset()[0]


def restore(env, snap: dict) -> None:
    """`gym_mujoco_restore`, then Meta-World's cached observation space recomputed from the restored
    `_partially_observable`. The cache is not plain data, so no snapshot holds it: a snapshot of an env
    never reset (a trial checkpointed at its first evaluation) restores `_partially_observable = True`
    beside the cache that set_state's reset deleted, and the next `set_task` failed deleting it again."""
    gym_mujoco_restore(env, snap)
    u = env.unwrapped
    vars(u).pop("sawyer_observation_space", None)
    u.sawyer_observation_space  # noqa: B018 - cached_property: reading it fills the cache


def touching_object(env, object_geom_id: int) -> bool:
    """Meta-World's `SawyerXYZEnv.touching_object` with the contact scan vectorized: the same contacts,
    their forces summed in the same order, so the same bool bit for bit (a test compares whole
    trajectories). Meta-World's Python loop over `data.contact` was a quarter of every env step."""
    contacts, data = env.data.contact, env.data
    g1, g2, addr = contacts.geom1, contacts.geom2, contacts.efc_address
    on_object = (g1 == object_geom_id) | (g2 == object_geom_id)
    forces = []
    for pad in ("leftpad_geom", "rightpad_geom"):
        pad_id = data.geom(pad).id
        forces.append(sum(data.efc_force[a] for a in addr[on_object & ((g1 == pad_id) | (g2 == pad_id))]))
    return 0 < forces[0] and 0 < forces[1]


_contacts_chosen = False


def use_fast_contacts(enabled: bool = True) -> None:
    """Install (or, for the equality test, remove) the vectorized `touching_object` on Meta-World's
    base env class. The first env built installs it unless a switch was set before."""
    global _contacts_chosen
    from metaworld.sawyer_xyz_env import SawyerXYZEnv

    _contacts_chosen = True
    if not hasattr(SawyerXYZEnv, "_loop_touching_object"):
        SawyerXYZEnv._loop_touching_object = SawyerXYZEnv.touching_object
    SawyerXYZEnv.touching_object = touching_object if enabled else SawyerXYZEnv._loop_touching_object


def _make(task: str, seed: int):
    import gymnasium as gym
    import metaworld  # noqa: F401 - registers the Meta-World ids

    if not _contacts_chosen:
        use_fast_contacts(True)
    return gym.make("Meta-World/MT1", env_name=task, seed=seed, disable_env_checker=True)


@register_suite("metaworld")
class MetaWorldSuite(Suite):
    tasks = TASKS
    # Tasks where the shared pretrained policy leaves room to improve (behaviour-cloned Gaussian success
    # 0.25 and 0.50, docs/reference/suites.md; reach, drawer-open and MT10's easy tasks start near 1.0).
    default_tasks = ("pick-place-v3", "push-v3")
    task_groups = {"MT10": MT10}
    preset_family = "manipulation"
    eval_rule = ("one 500-step episode per fixed state id (ML1 test task id % 50: goals held out from "
                 "training and demonstrations); success = info['success'] at any step")
    max_eval_envs = 10
    video_camera = ("corner2", True)  # Meta-World's cameras render upside down
    requires = (("metaworld", "diffrl-bench[metaworld]"),)

    def spec(self, task):
        # Observations are positions in metres, quaternions and gripper openings: [-1, 1] is the
        # identity map, used only without demos (the space's own goal bounds are 0..0).
        return EnvSpec(task, 39, 4, HORIZON, horizon_steps=4, act_steps=4, score="success",
                       obs_low=(-1.0,) * 39, obs_high=(1.0,) * 39)

    # 500-step episodes; evaluations are one episode per goal (a multiple of 50 states, ids % 50 cover
    # every goal once); a group iteration of 4 x 4 episodes is 8k env steps
    budget_overrides = {
        "quick": {"env_steps": 80_000, "eval_every": 40_000, "eval_episodes": 50, "demo_episodes": QUICK_DEMOS,
                  "rollout": {"n_envs": 16, "n_steps": 32, "n_groups": 4, "group_size": 4}},
        "standard": {"eval_episodes": 100,
                     "rollout": {"n_envs": 40, "n_steps": 100, "n_groups": 4, "group_size": 8}},
    }

    def budget(self, budget: Budget) -> Budget:
        budget = super().budget(budget)  # smoke: SMOKE_DEMOS demos, one batch of 10 evaluation envs
        return replace(budget, eval_episodes=10, demo_episodes=SMOKE_DEMOS) if budget.name == "smoke" else budget

    def speedups(self):
        return {"vectorized contact scan": use_fast_contacts}

    def make_env(self, task, n_envs, seed, tasks: tuple | None = None):
        self.check_available()
        seeds = np.random.default_rng(seed).integers(0, 2**31 - 1, n_envs)
        envs = [_make(task, int(s)) for s in seeds]
        tasks = tasks or _train_tasks(task)
        return GymChunkVecEnv(envs, self.spec(task), seed, lambda env, s: reset_to(env, tasks, s),
                              snapshot_fn=gym_mujoco_snapshot, restore_fn=restore)

    def make_eval_env(self, task, n_envs, seed):
        self.check_available()
        return self.make_env(task, n_envs, seed, _test_tasks(task))

    def official_evaluation(self, task, agent, episodes, seed):
        """`metaworld.evaluation.evaluation` on an MT1 vector env of one env with pseudorandom task
        selection, so `episodes` (a multiple of 50) cover every goal equally. Two settings make it run
        with metaworld 3.1.1 and gymnasium 1.4: autoreset in the same step (the evaluator reads
        `final_info`, which the default next-step autoreset never sets) and a new task at every reset
        (else the first reset finds no task set and fails in `_get_state_rand_vec`)."""
        import gymnasium as gym
        from metaworld.evaluation import evaluation

        self.check_available()
        if episodes % 50:
            from bench import UserError

            raise UserError(f"Meta-World's official evaluation runs a multiple of 50 episodes (one per goal), "
                            f"got {episodes}")
        if not _contacts_chosen:
            use_fast_contacts(True)
        envs = gym.make_vec("Meta-World/MT1", env_name=task, vector_strategy="sync", num_envs=1, seed=seed,
                            task_select="pseudorandom",
                            vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})
        try:
            envs.call("toggle_sample_tasks_on_reset", True)
            success, mean_return, _, returns = evaluation(agent, envs, num_episodes=episodes)
        finally:
            envs.close()
        return {"success_rate": float(success), "return_mean": float(mean_return), "episodes": episodes,
                "evaluator": "metaworld.evaluation.evaluation (MT1, pseudorandom tasks, 1 env, same-step autoreset)"}

    def demo_provenance(self, task):
        prov = {"expert": f"metaworld.policies.ENV_POLICY_MAP[{task!r}]", "action_noise_std": NOISE_STD,
                "clip": [-1, 1], "horizon": HORIZON, "success_tail": SUCCESS_TAIL,
                "states": "MT1(seed=0) train task (id % 50), ids from default_rng(seed)"}
        if task in WORSE_OPERATOR:  # (absent otherwise: proficient-only demos keep their cache keys)
            prov["worse_operator"] = worse_operator(*WORSE_OPERATOR[task],
                                                    "object start + (1 - shortfall) (goal - object start)")
        return prov

    def demos(self, task, n_episodes, seed):
        self.check_available()
        from metaworld.policies import ENV_POLICY_MAP

        with preserved_global_rng(), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
            expert = ENV_POLICY_MAP[task]()
            env, tasks = _make(task, seed), _train_tasks(task)
            rng = np.random.default_rng(seed)
            share, shortfall = WORSE_OPERATOR.get(task, (0.0, 0.0))
            n_worse = round(share * n_episodes)
            out = []
            for i, state_id in enumerate(rng.integers(0, 2**31 - 1, n_episodes)):
                obs = reset_to(env, tasks, int(state_id))
                act = stopping_short(expert.get_action, obs, shortfall) if i < n_worse else expert.get_action
                out.append(noisy_expert_episode(obs, env.step, act, rng, NOISE_STD, HORIZON, SUCCESS_TAIL))
            env.close()
        return out
