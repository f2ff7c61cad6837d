"""diffrl-bench: a harness that compares RL fine-tuning methods for diffusion policies."""

__version__ = "0.1.0"
RESULTS_SCHEMA_VERSION = 2  # 2: eval_sampler, eval_env_steps, eval_s, resume_exact


# The public API: `from bench import Method, register_method, ...`. Resolved on first use, so that
# `import bench` stays light and the contracts' modules can import from bench themselves.
_API = {
    "Method": "bench.method", "GroupMethod": "bench.method", "TrialContext": "bench.method",
    "Suite": "bench.suite", "EnvSpec": "bench.suite", "ChunkVecEnv": "bench.suite",
    "Budget": "bench.config", "register_method": "bench.registry", "register_suite": "bench.registry",
    "load_policy": "bench.export", "LoadedPolicy": "bench.export",
    "SamplerConfig": "bench.policies.diffusion", "gae_targets": "bench.ppo", "clipped_policy_loss": "bench.ppo",
    "collect_episodes": "bench.rollout", "StepCollector": "bench.rollout",
    "OnPolicyMethod": "bench.onpolicy", "GroupPGMethod": "bench.grouppg",
    "Critic": "bench.policies.nets", "RunningReturnStd": "bench.advantage",
    "normalize": "bench.ppo", "minibatches": "bench.ppo", "optimizer_step": "bench.ppo",
    "group_rollout": "bench.groups", "chain_step_loss": "bench.ppo",
    "DiffusionPolicy": "bench.policies.diffusion", "GaussianPolicy": "bench.policies.gaussian",
    "FlowPolicy": "bench.policies.flow",
}
__all__ = ["RESULTS_SCHEMA_VERSION", *_API]


def __getattr__(name: str):
    if name in _API:
        import importlib

        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'bench' has no attribute {name!r}")
