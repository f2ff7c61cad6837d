"""How far each update moves a method's evaluation policy, in action space.

Builds a trial exactly as `bench run` does (pretrained checkpoint, config, seeds), collects probe
observations by running the pretrained evaluation policy for a few chunk steps from fixed states, then runs
training iterations and prints, after each, the change of the evaluation actions on those observations
(same observations, same evaluation noise before and after the update), the share of that change that is
one shift common to every observation, and the method's own update statistics (surrogate KL, clip
fraction).

    .venv/bin/python scripts/update_size.py --suite metaworld --task push-v3 --method neighbor_grpo
    .venv/bin/python scripts/update_size.py --suite toy --task reach --method grpo --budget smoke --set clip=0.2
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from bench.rollout import collect_episodes
from bench.seeding import derive_seed
from bench.suite import wrap_env
from bench.trial import TrialSpec, build_method


def probe_observations(method, ctx, n_envs: int, chunk_steps: int) -> torch.Tensor:
    """Normalized observations (P, obs_dim) met by the untrained evaluation policy in n_envs episodes of
    at most chunk_steps chunks, from fixed states of a separate env."""
    env = wrap_env(ctx.suite.make_env(ctx.task, n_envs, derive_seed(ctx.suite.name, ctx.task, "probe-env")),
                   ctx.env_spec)
    gen = torch.Generator().manual_seed(0)
    ids = derive_seed(ctx.suite.name, ctx.task, "probe") + np.arange(n_envs)
    batch = collect_episodes(env, ctx.normalizer, lambda o: (method.act(o, True, gen), {}), ids,
                             max_chunk_steps=chunk_steps)
    env.close()
    return batch.obs[batch.mask]


def eval_actions(method, obs: torch.Tensor) -> torch.Tensor:
    """obs (P, obs_dim) -> evaluation chunks (P, Ta, Da), the same evaluation noise every call."""
    with torch.no_grad():
        return method.act(obs, True, torch.Generator().manual_seed(1))


def common_shift_share(delta: torch.Tensor) -> float:
    """delta (P, Ta, Da) action changes -> the share of their mean square that one change common to all P
    observations explains (1: the same shift everywhere; about 1/P: unrelated changes; 0 without change)."""
    total = delta.pow(2).mean(0).sum()
    return float(delta.mean(0).pow(2).sum() / total) if total > 0 else 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--method", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--budget", default="quick")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--probe-envs", type=int, default=8)
    ap.add_argument("--probe-chunks", type=int, default=40)
    args = ap.parse_args()
    over = tuple(sorted(tuple(s.split("=", 1)) for s in args.set))
    method, ctx = build_method(TrialSpec(args.suite, args.task, args.method, args.seed, args.budget, over))
    obs = probe_observations(method, ctx, args.probe_envs, args.probe_chunks)
    print(f"{args.suite}/{args.task}/{args.method} seed {args.seed} {args.budget} {dict(over)}: "
          f"{len(obs)} probe observations")
    for it in range(1, args.iterations + 1):
        before = eval_actions(method, obs)
        metrics = method.train_iteration()
        delta = eval_actions(method, obs) - before
        stats = "  ".join(f"{k} {metrics[k]:.4g}" for k in ("approx_kl", "clipfrac", "score_mean", "train_return")
                          if k in metrics)
        print(f"iteration {it}: mean |da| {delta.abs().mean():.4f}  max {delta.abs().max():.3f}  common shift "
              f"{common_shift_share(delta):.2f}  (mean |a| {before.abs().mean():.3f}; grad steps so far "
              f"{ctx.counters.grad_steps})  {stats}")
    ctx.env.close()


if __name__ == "__main__":
    main()
