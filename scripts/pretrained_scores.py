"""The shared pretrained policy's score on each real suite's default tasks, for both policy families:
exactly the env-step-0 evaluation of a seed-0 `quick` trial (GRPO's harness DDPM sampler for the
diffusion family, the mean for the Gaussian one), from the same cache entries the trials use.
Writes docs/results/pretrained-scores.md and .json. Run: .venv/bin/python scripts/pretrained_scores.py [suite ...]"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

from bench.evaluation import Evaluator
from bench.export import EvalParts, act_with
from bench.method import EVAL_SAMPLER
from bench.overrides import trial_config
from bench.pretrain import pretrain
from bench.registry import SUITES
from bench.trial import TrialSpec, pretrain_args

FAMILIES = {"diffusion": "grpo", "gaussian": "gaussian_ppo"}  # a method of each family with the harness sampler
OUT = Path(__file__).resolve().parent.parent / "docs" / "results" / "pretrained-scores"


def score(suite_name: str, task: str, method: str) -> dict:
    spec = TrialSpec(suite_name, task, method, 0, "quick")
    suite, method_cls, budget, _, settings = trial_config(spec)
    args = pretrain_args(spec)
    t0 = time.perf_counter()
    policy, normalizer, info, built_s = pretrain(*args)
    env_spec = settings.chunk.apply(suite.spec(task))
    ev = Evaluator(suite, task, env_spec, budget.eval_episodes, spec.seed)
    parts = EvalParts(EVAL_SAMPLER if method_cls.policy_family == "diffusion" else None)
    try:
        det = env_spec.eval_deterministic
        rets, succ, _ = ev.run(normalizer, lambda o: act_with(policy, parts, o, ev.generator, det))
    finally:
        ev.close()
    norm = suite.normalized_score(task, rets, succ)
    return {"suite": suite_name, "task": task, "family": method_cls.policy_family,
            "normalized_score": float(norm.mean()),
            "success_rate": float(succ.mean()), "return_mean": float(rets.mean()), "episodes": len(rets),
            "bc_steps": info["bc_steps"], "kept_step": info["kept_step"], "seconds": time.perf_counter() - t0}


def main(suites: list[str]) -> None:
    torch.set_num_threads(1)
    path = OUT.with_suffix(".json")
    rows = json.loads(path.read_text()) if path.exists() else []
    done = {(r["suite"], r["task"], r["family"]) for r in rows}
    for name in suites:
        for task in SUITES.get(name)().default_tasks:
            for family, method in FAMILIES.items():
                if (name, task, family) in done:
                    continue
                rows.append(score(name, task, method))
                print(json.dumps(rows[-1]), flush=True)
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(rows, indent=1) + "\n")
    lines = ["# Pretrained scores on the default tasks (env step 0 of a seed-0 quick trial)", "",
             "| suite | task | family | normalized score | success | return | episodes | BC steps (kept) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["suite"], r["task"], r["family"])):
        lines.append(f"| {r['suite']} | {r['task']} | {r['family']} | {r['normalized_score']:.1f} | "
                     f"{r['success_rate']:.2f} | {r['return_mean']:.1f} | {r['episodes']} | "
                     f"{r['bc_steps']:,} ({r['kept_step']:,}) |")
    OUT.with_suffix(".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:] or ["metaworld", "robosuite", "gym"])
