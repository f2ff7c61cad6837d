"""How long `bench report` takes on a large results table (for a future `bench perf` command).

time_report(n) synthesizes n trials (10 tasks x 10 methods x ceil(n / 100) seeds, cut at n; 11 evaluation
points each; one trial in a hundred failed) with the results schema, writes them as a results directory, and
times generate() on it.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from bench import RESULTS_SCHEMA_VERSION
from bench import results as res
from bench.stats import DEFAULT_REPS

N_TASKS, N_METHODS, N_EVALS, ENV_STEPS = 10, 10, 11, 1_000_000


def synthetic_results(n_trials: int = 1000, seed: int = 0, n_tasks: int = N_TASKS, n_methods: int = N_METHODS,
                      fail_rate: float = 0.01) -> pd.DataFrame:
    """-> a results table (COLUMNS schema) of n_trials trials of one suite and budget: seed-major order over
    (seed, task, method), so a cut at n_trials leaves the last seed incomplete."""
    rng = np.random.default_rng(seed)
    seeds = max(1, math.ceil(n_trials / (n_tasks * n_methods)))
    meta = json.dumps({"versions": {"diffrl-bench": "synthetic"}, "git_rev": "synthetic", "hardware": "synthetic",
                       "budget_spec": {"name": "synthetic", "env_steps": ENV_STEPS}, "eval_rule": "synthetic"},
                      sort_keys=True)
    steps = np.linspace(0, ENV_STEPS, N_EVALS).astype(np.int64)
    rows, n = [], 0
    for s in range(seeds):
        for t in range(n_tasks):
            for m in range(n_methods):
                if n == n_trials:
                    break
                n += 1
                key = {"suite": "synth", "task": f"task{t:02d}", "method": f"method{m:02d}", "seed": s,
                       "budget": "synthetic", "config_hash": f"{t:02d}{m:02d}"}
                base = {**key, "trial_id": res.trial_id(key), "config": "{}", "meta": meta, "metrics": "{}",
                        "schema_version": RESULTS_SCHEMA_VERSION, "finished_at": "2026-01-01T00:00:00+00:00"}
                if rng.random() < fail_rate:
                    rows.append({**base, "status": "failed", "eval_index": -1, "error": "RuntimeError: synthetic",
                                 "wall_s": 1.0})
                    continue
                skill = 20 + 6 * m + 10 * rng.standard_normal()
                score = np.clip(skill * steps / ENV_STEPS + 15 + 3 * rng.standard_normal(N_EVALS), 0, 100)
                wall = np.cumsum(rng.uniform(5, 10, N_EVALS)) * (1 + m / 5)
                for i in range(N_EVALS):
                    rows.append({**base, "status": "ok", "error": "", "eval_index": i, "iteration": i,
                                 "env_steps": int(steps[i]), "wall_s": float(wall[i]), "nfe": int(steps[i]) * (m + 1),
                                 "grad_steps": i * 10, "episodes_seen": i * 100, "return_mean": float(score[i]),
                                 "return_std": 1.0, "success_rate": float(score[i]) / 100,
                                 "normalized_score": float(score[i]), "eval_episodes": 64,
                                 "eval_sampler": "ode" if m == 1 else "ddpm"})
    return pd.DataFrame(rows).reindex(columns=res.COLUMNS)


def time_report(n_trials: int = 1000, reps: int = DEFAULT_REPS) -> float:
    """Seconds that generate() takes on a synthetic table of n_trials trials (table synthesis not counted)."""
    from bench.report import generate

    with tempfile.TemporaryDirectory(prefix="bench-perf-") as tmp:
        results_dir, out_dir = Path(tmp) / "results", Path(tmp) / "report"
        results_dir.mkdir()
        res.write(results_dir, synthetic_results(n_trials))
        t0 = time.perf_counter()
        generate(results_dir, out_dir, reps=reps)
        return time.perf_counter() - t0
