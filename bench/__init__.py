"""diffrl-bench: a harness that compares RL fine-tuning methods for diffusion policies."""

__version__ = "0.1.0"
RESULTS_SCHEMA_VERSION = 2  # 2: eval_sampler, eval_env_steps, eval_s, resume_exact
