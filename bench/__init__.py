"""diffrl-bench: a harness that compares RL fine-tuning methods for diffusion policies."""

__version__ = "0.1.0"
RESULTS_SCHEMA_VERSION = 2  # 2: eval_sampler, eval_env_steps, eval_s, resume_exact

from bench import numerics as _numerics  # noqa: E402 - before anything loads torch

_numerics.pin()


# The public API: `from bench import Method, register_method, ...`. Resolved on first use, so that
# `import bench` stays light and the contracts' modules can import from bench themselves.
_API = {
    "Method": "bench.method", "GroupMethod": "bench.method", "TrialContext": "bench.method",
    "Suite": "bench.suite", "EnvSpec": "bench.suite", "ChunkVecEnv": "bench.suite",
    "Budget": "bench.config", "register_method": "bench.registry", "register_suite": "bench.registry",
    "load_policy": "bench.export", "LoadedPolicy": "bench.export",
    "SamplerConfig": "bench.policies.diffusion", "gae_targets": "bench.updates", "clipped_policy_loss": "bench.updates",
    "collect_episodes": "bench.rollout", "StepCollector": "bench.rollout",
    "OnPolicyMethod": "bench.onpolicy", "GroupPGMethod": "bench.grouppg", "OffPolicyMethod": "bench.offpolicy",
    "ReplayBuffer": "bench.replay", "ReplayBatch": "bench.replay", "QEnsemble": "bench.policies.sac",
    "SquashedGaussian": "bench.policies.sac", "Temperature": "bench.policies.sac", "polyak": "bench.policies.sac",
    "td_target": "bench.offpolicy", "ensemble_mse": "bench.offpolicy", "descend": "bench.offpolicy",
    "combine_q": "bench.policies.sac",
    "squashed_sample": "bench.policies.sac", "NoiseSteer": "bench.policies.sac",
    "Critic": "bench.policies.nets", "RunningReturnStd": "bench.advantage",
    "normalize": "bench.updates", "minibatches": "bench.updates", "optimizer_step": "bench.updates",
    "group_rollout": "bench.groups", "chain_step_loss": "bench.updates",
    "DiffusionPolicy": "bench.policies.diffusion", "GaussianPolicy": "bench.policies.gaussian",
    "FlowPolicy": "bench.policies.flow",
    # what a suite needs beyond the contract: its episodes and step records, the gymnasium adapter and
    # observation history, MuJoCo snapshots for bit-exact resume, seeding, hashing and the cache
    "Episode": "bench.data", "noisy_expert_episode": "bench.data", "cache_dir": "bench.data",
    "worse_operator": "bench.data", "file_sha256": "bench.data", "ChunkStep": "bench.suite",
    "GymChunkVecEnv": "bench.suite",
    "ObsHistory": "bench.suite", "wrap_env": "bench.suite", "preserved_global_rng": "bench.suite",
    "gym_mujoco_snapshot": "bench.snapshot", "gym_mujoco_restore": "bench.snapshot", "mj_state": "bench.snapshot",
    "mj_restore": "bench.snapshot", "object_state": "bench.snapshot", "restore_object": "bench.snapshot",
    "generator_from_state": "bench.snapshot", "derive_seed": "bench.seeding", "stable_hash": "bench.config",
    "note": "bench.progress",
    # what methods of in-tree quality use: the networks' building blocks, re-scoring and critic helpers,
    # the demonstrations (DLPO), the frozen-network evaluation parts (DPPO), the critic warm-up stats
    "mlp": "bench.policies.nets", "ResidualMLP": "bench.policies.nets", "normal_logprob": "bench.policies.nets",
    "run_on_device": "bench.policies.nets", "LOG_2PI": "bench.policies.nets", "pair_value_loss": "bench.updates",
    "mean_stats": "bench.updates", "NO_POLICY_STATS": "bench.onpolicy", "EvalParts": "bench.export",
    "demo_tensors": "bench.pretrain", "get_demos": "bench.pretrain", "split_demos": "bench.pretrain",
    "UserError": "bench.errors",
}
__all__ = ["RESULTS_SCHEMA_VERSION", *_API]


def __getattr__(name: str):
    if name in _API:
        import importlib

        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'bench' has no attribute {name!r}")
