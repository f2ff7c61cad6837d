"""`gym`: gymnasium MuJoCo locomotion (v5): hopper, walker2d, halfcheetah, ant.

- 1000-step episodes; `reset_to(env, s)` is `env.reset(seed=s)` (bitwise identical for one seed).
- Score: return, D4RL-style normalized with D4RL's -v2 random/expert reference returns (v5 envs, so
  the label is "D4RL-style", not D4RL).
- Demos: no dataset can be downloaded, so an expert is trained here with stable-baselines3 PPO
  (defaults, seed 0, 1 torch thread). A checkpoint is saved every `ckpt_every` steps and evaluated
  deterministically on 5 seeded episodes; the first one whose mean return lies in the task's
  "medium" band is chosen (if none does by `max_steps`, the one closest to the band). It is cached
  under cache_dir()/experts/gym/<task>/<recipe hash>/ and rolled out stochastically from seeded
  resets: policy mean + 0.5 x its own std x N(0, 1), clipped to [-1, 1]. (PPO's std is still large
  at these checkpoints: at the full std hopper's demos average ~720 instead of ~1250.)
- Smoke budget: a tiny expert (one 4096-step PPO run, no band) so smoke trials and tests take
  seconds; its demos are near-random and only exercise the plumbing. `budget()` switches it on.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from bench import (
    Budget,
    EnvSpec,
    Episode,
    GymChunkVecEnv,
    Suite,
    cache_dir,
    file_sha256,
    gym_mujoco_restore,
    gym_mujoco_snapshot,
    note,
    preserved_global_rng,
    register_suite,
    stable_hash,
)


@dataclass(frozen=True)
class ExpertRecipe:
    env_id: str
    band: tuple[float, float]  # deterministic-eval return that counts as "medium"
    max_steps: int  # training stops here at the latest
    ckpt_every: int = 20_480  # 10 PPO rollouts of 2048 steps
    eval_episodes: int = 5
    seed: int = 0
    algo: str = "sb3 PPO MlpPolicy defaults, 1 torch thread"


# task: (env id, random return, expert return, medium band, max expert training steps)
TASKS = {
    "hopper": ("Hopper-v5", -20.272305, 3234.3, (1000.0, 2000.0), 300_000),
    "walker2d": ("Walker2d-v5", 1.629008, 4592.3, (1500.0, 3500.0), 600_000),
    "halfcheetah": ("HalfCheetah-v5", -280.178953, 12135.0, (1500.0, 5000.0), 600_000),
    "ant": ("Ant-v5", -325.6, 3879.7, (1000.0, 3000.0), 600_000),
}
DIMS = {"hopper": (11, 3), "walker2d": (17, 6), "halfcheetah": (17, 6), "ant": (105, 8)}
SMOKE_STEPS = 4096
DEMO_STD_SCALE = 0.5  # demos sample the expert with half its own std
OBS_BOX = 10.0  # fixed normalization box used only without demos (init=scratch)


def _make(env_id: str):
    import gymnasium as gym

    return gym.make(env_id, disable_env_checker=True)


def _policy_actions(model, obs: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
    """Batched SB3 Gaussian policy: the mean (deterministic) or mean + scaled std * N(0, 1) from `rng`.
    A SAC policy (no action distribution to read) acts deterministically only: tanh of its mean."""
    import torch

    if not hasattr(model.policy, "get_distribution"):
        if rng is not None:
            raise ValueError("stochastic actions are read from a policy's distribution; this one has none")
        return np.clip(model.predict(obs, deterministic=True)[0].astype(np.float64), -1.0, 1.0)
    with torch.no_grad():
        dist = model.policy.get_distribution(torch.as_tensor(obs, dtype=torch.float32)).distribution
        a = dist.mean.numpy().astype(np.float64)
        if rng is not None:
            a = a + DEMO_STD_SCALE * dist.stddev.numpy() * rng.standard_normal(a.shape)
    return np.clip(a, -1.0, 1.0)


def rollout(model, env_id: str, seeds: list[int], rng: np.random.Generator | None, pool: int = 32) -> list[Episode]:
    """One episode per reset seed, `pool` envs stepped together with one batched policy call."""
    envs = [_make(env_id) for _ in range(min(pool, len(seeds)))]
    out: list[Episode] = []
    for start in range(0, len(seeds), len(envs)):
        wave = seeds[start:start + len(envs)]
        obs = np.stack([envs[i].reset(seed=int(s))[0] for i, s in enumerate(wave)])
        traj = [([], [], []) for _ in wave]
        alive = np.ones(len(wave), bool)
        term = np.zeros(len(wave), bool)
        final = [None] * len(wave)
        while alive.any():
            idx = np.flatnonzero(alive)
            acts = _policy_actions(model, obs[idx], rng)
            for j, i in enumerate(idx):
                o2, r, te, tr, _ = envs[i].step(acts[j])
                traj[i][0].append(obs[i].copy()), traj[i][1].append(acts[j]), traj[i][2].append(float(r))
                obs[i] = o2
                if te or tr:
                    alive[i], term[i], final[i] = False, bool(te), np.array(o2)
        out += [Episode(np.array(o), np.array(a), np.array(r), bool(term[i]), False, final[i])
                for i, (o, a, r) in enumerate(traj)]
    for e in envs:
        e.close()
    return out


def _band_distance(ret: float, band: tuple[float, float]) -> float:
    return max(band[0] - ret, 0.0, ret - band[1])


def expert(task: str, recipe: ExpertRecipe, log=note) -> tuple[Path, dict]:
    """Train (or load from cache) the expert for `recipe`; -> (chosen checkpoint, its record). A cached
    expert is verified first (its record readable, the chosen checkpoint's SHA-256 as recorded); a
    damaged one is moved aside, retrained (seeded: the same weights) and reported in one warning line."""
    import fcntl

    root = cache_dir() / "experts" / "gym" / task / stable_hash(asdict(recipe))
    root.parent.mkdir(parents=True, exist_ok=True)
    chosen = root / "chosen.json"
    with open(root.with_name(root.name + ".lock"), "w") as lock:  # parallel trials of one task train it once
        fcntl.flock(lock, fcntl.LOCK_EX)
        problem = expert_problem(root) if chosen.exists() else ""
        if problem:
            aside = root.with_name(f"{root.name}.corrupt-{time.strftime('%Y%m%d%H%M%S')}")
            os.replace(root, aside)
            print(f"bench: warning: the cached {recipe.env_id} expert is damaged ({problem}); moved to "
                  f"{aside.name} and retrained", file=sys.stderr, flush=True)
        if not chosen.exists():
            root.mkdir(parents=True, exist_ok=True)
            log(f"training the SB3 PPO expert for {recipe.env_id} (cached under {root})")
            with preserved_global_rng():
                info = _train(recipe, root, log)
            info["sha256"] = file_sha256(root / f"ckpt_{info['chosen_steps']}.zip")
            tmp = chosen.with_suffix(f".tmp{os.getpid()}")
            tmp.write_text(json.dumps(info, indent=2))
            os.replace(tmp, chosen)
    info = json.loads(chosen.read_text())
    return root / f"ckpt_{info['chosen_steps']}.zip", info


def expert_problem(root: Path) -> str:
    """What is wrong with the cached expert in `root` ("" if nothing): its record or chosen checkpoint."""
    import zipfile

    try:
        info = json.loads((root / "chosen.json").read_text())
        path = root / f"ckpt_{int(info['chosen_steps'])}.zip"
    except Exception as exc:
        return f"chosen.json unreadable: {type(exc).__name__}"
    if not path.exists():
        return f"{path.name} missing"
    if "sha256" in info:  # recorded since experts are verified; older entries get a zip check
        return "" if file_sha256(path) == info["sha256"] else f"{path.name} does not match its SHA-256"
    try:
        with zipfile.ZipFile(path) as z:
            return "" if z.testzip() is None else f"{path.name} has a corrupt member"
    except Exception as exc:
        return f"{path.name} unreadable: {type(exc).__name__}"


def _train(recipe: ExpertRecipe, root: Path, log) -> dict:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        t0 = time.perf_counter()
        model = PPO("MlpPolicy", _make(recipe.env_id), seed=recipe.seed, device="cpu", verbose=0)
        model.set_logger(Logger(None, []))  # SB3's default logger makes a /tmp/SB3-<date> folder per learn()
        seeds = [10**6 + i for i in range(recipe.eval_episodes)]
        evals = []
        while model.num_timesteps < recipe.max_steps:
            model.learn(recipe.ckpt_every, reset_num_timesteps=False)
            model.save(root / f"ckpt_{model.num_timesteps}.zip")
            ret = float(np.mean([e.rewards.sum() for e in rollout(model, recipe.env_id, seeds, None)]))
            evals.append({"steps": model.num_timesteps, "eval_return": ret, "wall_s": time.perf_counter() - t0})
            log(f"training the SB3 PPO expert for {recipe.env_id}: {model.num_timesteps:,}/"
                f"{recipe.max_steps:,} steps (the cap; it stops in its return band {recipe.band}), eval return "
                f"{ret:.0f}, {time.perf_counter() - t0:.0f} s")
            if _band_distance(ret, recipe.band) == 0.0:
                break
        best = min(evals, key=lambda e: (_band_distance(e["eval_return"], recipe.band), e["steps"]))
        return {"chosen_steps": best["steps"], "chosen_eval_return": best["eval_return"],
                "in_band": _band_distance(best["eval_return"], recipe.band) == 0.0,
                "train_wall_s": time.perf_counter() - t0, "evals": evals, "recipe": asdict(recipe)}
    finally:
        torch.set_num_threads(threads)


@register_suite("gym")
class GymSuite(Suite):
    tasks = tuple(TASKS)
    default_tasks = ("hopper", "walker2d", "halfcheetah")
    preset_family = "locomotion"
    eval_rule = ("one 1000-step episode per fixed reset seed; score = D4RL-style normalized return "
                 "(-v2 references, v5 envs)")
    max_eval_envs = 16
    requires = tuple((module, "diffrl-bench[gym]") for module in ("gymnasium", "mujoco", "stable_baselines3"))

    def __init__(self):
        self.smoke = False  # set by budget("smoke"): tiny expert, few demos

    def spec(self, task):
        env_id, r_random, r_expert, _, _ = TASKS[task]
        obs_dim, act_dim = DIMS[task]
        return EnvSpec(task, obs_dim, act_dim, 1000, horizon_steps=4, act_steps=4, score="return",
                       return_random=r_random, return_expert=r_expert,
                       obs_low=(-OBS_BOX,) * obs_dim, obs_high=(OBS_BOX,) * obs_dim)

    def recipe(self, task) -> ExpertRecipe:
        env_id, _, _, band, max_steps = TASKS[task]
        r = ExpertRecipe(env_id, band, max_steps)
        return replace(r, band=(-np.inf, np.inf), max_steps=SMOKE_STEPS, ckpt_every=SMOKE_STEPS) if self.smoke else r

    # 1,000-step episodes: a group iteration of 4 x 4 episodes is 16k env steps, so quick has 200k
    budget_overrides = {
        "quick": {"env_steps": 200_000, "eval_every": 50_000, "eval_episodes": 50,
                  "rollout": {"n_envs": 16, "n_steps": 64, "n_groups": 4, "group_size": 4}},
        "standard": {"eval_episodes": 50,
                     "rollout": {"n_envs": 40, "n_steps": 100, "n_groups": 4, "group_size": 4}},
    }

    def budget(self, budget: Budget) -> Budget:
        self.smoke = budget.name == "smoke"
        budget = super().budget(budget)
        return replace(budget, demo_episodes=min(budget.demo_episodes, 10)) if self.smoke else budget

    def make_env(self, task, n_envs, seed):
        self.check_available()
        envs = [_make(TASKS[task][0]) for _ in range(n_envs)]
        return GymChunkVecEnv(envs, self.spec(task), seed, lambda env, s: env.reset(seed=s)[0],
                              success_fn=lambda info: False, snapshot_fn=gym_mujoco_snapshot,
                              restore_fn=gym_mujoco_restore)

    def demo_provenance(self, task):
        return {"expert": asdict(self.recipe(task)), "smoke_expert": self.smoke,
                "sampling": f"SB3 policy mean + {DEMO_STD_SCALE} x its std x N(0,1), clipped to [-1, 1]",
                "resets": "reset(seed) with seeds drawn from default_rng(seed)", "horizon": 1000}

    def demos(self, task, n_episodes, seed):
        self.check_available()
        from stable_baselines3 import PPO

        path, _ = expert(task, self.recipe(task))
        with preserved_global_rng():
            model = PPO.load(path, device="cpu")
            rng = np.random.default_rng(seed)
            seeds = [int(s) for s in rng.integers(0, 2**31 - 1, n_episodes)]
            return rollout(model, TASKS[task][0], seeds, rng)
