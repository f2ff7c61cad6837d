"""diffrl-bench: a harness that compares RL fine-tuning methods for diffusion policies."""

__version__ = "0.1.0"
RESULTS_SCHEMA_VERSION = 2  # 2: eval_sampler, eval_env_steps, eval_s, resume_exact


def __getattr__(name: str):
    """The public API, imported on first use (so that `import bench` stays light)."""
    if name in ("load_policy", "LoadedPolicy"):
        from bench import export

        return getattr(export, name)
    raise AttributeError(f"module 'bench' has no attribute {name!r}")
