"""The harness's evaluation protocol, shared by trials and `bench eval`: one episode from each of a
fixed list of state ids, in batches of the suite's evaluation envs, with common random numbers (the
same noise at every evaluation of a (suite, task, seed)). Success-scored episodes end at their first
success."""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np
import torch

from bench.data import Normalizer
from bench.rollout import evaluate
from bench.seeding import derive_seed
from bench.suite import EVAL_STATE_BASE, wrap_env


def eval_state_ids(suite_name: str, task: str, episodes: int) -> np.ndarray:
    """(episodes,) the state ids every evaluation of (suite, task) starts from, at EVAL_STATE_BASE and
    above: disjoint from every id training, group rollouts and demonstrations draw."""
    return EVAL_STATE_BASE + derive_seed(suite_name, task, "eval") + np.arange(episodes, dtype=np.int64)


class Evaluator:
    """Evaluation of one (suite, task, seed): its env, state ids and common-random-number generator.
    env_spec: the env's spec with the trial's chunk settings (observation history is applied here)."""

    def __init__(self, suite, task: str, env_spec, episodes: int, seed: int, last_episodes: int = 0,
                 n_envs: int | None = None):
        """episodes: each evaluation's; last_episodes: the last one's, when more (its first `episodes` are an
        ordinary evaluation's: the envs run the same batches of states with the same noise); n_envs: the
        parallel envs (default min(episodes, suite.max_eval_envs)), which fix how the noise is drawn."""
        n_envs = n_envs or min(episodes, suite.max_eval_envs)
        self.episodes, self.last_episodes = episodes, max(episodes, last_episodes)
        self.env = wrap_env(suite.make_eval_env(task, n_envs, derive_seed(suite.name, task, "eval-env")), env_spec)
        self.state_ids = eval_state_ids(suite.name, task, self.last_episodes)
        self.noise_seed = derive_seed(suite.name, task, seed, "eval-noise")
        self.generator = torch.Generator()
        self.end_on_success = env_spec.score == "success"

    def run(self, normalizer: Normalizer, act: Callable[[torch.Tensor], torch.Tensor], last: bool = False
            ) -> tuple[np.ndarray, np.ndarray, int]:
        """-> (returns (E,), successes (E,), env steps), E = episodes (last_episodes when `last`). `act` maps
        normalized observations to normalized chunks and draws its noise from `self.generator`, reseeded
        here (common random numbers)."""
        self.generator.manual_seed(self.noise_seed)
        ids = self.state_ids[:self.last_episodes if last else self.episodes]
        with torch.inference_mode():
            return evaluate(self.env, normalizer, act, ids, end_on_success=self.end_on_success)

    def close(self) -> None:
        self.env.close()


def _target(path, suite_name: str | None, task: str | None, seed: int | None) -> tuple:
    """An exported policy and what to evaluate it on: its own suite, task and seed unless given, checked
    (task known, simulator installed, matching observation and action sizes) -> (policy, suite, task, seed)."""
    from bench.errors import UserError
    from bench.export import load_policy
    from bench.registry import SUITES

    policy = load_policy(path)
    prov = policy.provenance
    suite = SUITES.get(suite_name or prov["suite"])()
    task = task or prov["task"]
    suite.resolve_tasks(task)
    suite.check_available()
    own, raw = suite.spec(task), policy.env_spec
    if (own.obs_dim, own.act_dim) != (raw.obs_dim, raw.act_dim):
        raise UserError(f"the policy in {path} acts on {raw.obs_dim}-d observations and {raw.act_dim}-d actions; "
                        f"{suite.name}/{task} has {own.obs_dim} and {own.act_dim}")
    return policy, suite, task, (prov.get("seed", 0) if seed is None else seed)


def evaluate_policy(path, suite_name: str | None = None, task: str | None = None, episodes: int | None = None,
                    seed: int | None = None) -> dict:
    """`bench eval --protocol bench`: an exported policy under this harness's protocol. With the
    defaults (the trial's suite, task, evaluation episodes and seed) it reproduces the trial's final
    evaluation exactly: the same states and the same noise. -> scores and the trial's own, for comparison."""
    from bench.config import get_budget

    policy, suite, task, seed = _target(path, suite_name, task, seed)
    prov = policy.provenance
    final = prov.get("final_evaluation", {})
    episodes = episodes or int(final.get("eval_episodes") or suite.budget(get_budget("quick")).last_eval_episodes)
    # the trial's parallel envs, which fix how its noise was drawn (exports before they were recorded: the default)
    ev = Evaluator(suite, task, policy.env_spec, episodes, seed, n_envs=final.get("eval_envs"))
    policy.generator = ev.generator
    try:
        rets, succ, steps = ev.run(policy.normalizer, policy.act_chunk)
    finally:
        ev.close()
    norm = suite.normalized_score(task, rets, succ)
    out = {"suite": suite.name, "task": task, "episodes": episodes, "seed": seed, "protocol": "bench",
           "normalized_score": float(norm.mean()), "success_rate": float(succ.mean()),
           "return_mean": float(rets.mean()), "eval_env_steps": steps}
    same_setup = (suite.name, task, episodes, seed) == (prov.get("suite"), prov.get("task"),
                                                         final.get("eval_episodes"), prov.get("seed"))
    if final and same_setup:
        out["trial_final"] = {k: final[k] for k in ("normalized_score", "success_rate", "return_mean")}
        out["reproduces_trial"] = all(out[k] == final[k] for k in out["trial_final"])
    return out


class PolicyAgent:
    """An exported policy in the shape simulators' evaluators call: `eval_action(obs)` on raw batched
    observations, `reset(mask)` at episode ends (clearing those envs' chunk buffers and history)."""

    def __init__(self, policy):
        self.policy = policy

    def eval_action(self, obs):
        return self.policy.act(obs)

    def reset(self, env_mask):
        self.policy.reset(env_mask)


def official_evaluate_policy(path, suite_name: str | None = None, task: str | None = None,
                             episodes: int | None = None, seed: int | None = None) -> dict:
    """`bench eval --protocol official`: the policy under the suite's own evaluator."""
    policy, suite, task, seed = _target(path, suite_name, task, seed)
    policy.seed(derive_seed(suite.name, task, seed, "official-eval-noise"))
    episodes = episodes or 50
    with warnings.catch_warnings():  # the reference evaluator's env checker on the simulator's own spaces
        warnings.filterwarnings("ignore", category=UserWarning, module=r"gymnasium\.utils\.passive_env_checker")
        out = suite.official_evaluation(task, PolicyAgent(policy), episodes, seed)
    score = 100.0 * out["success_rate"] if suite.spec(task).score == "success" else float("nan")
    return {"suite": suite.name, "task": task, "seed": seed, "protocol": "official", "normalized_score": score,
            **out}
