"""Side-by-side peers for `bench perf --peers` and `--scaleout`, each measured in the same run as
what it is compared with.

(a) Gaussian PPO vs stable-baselines3 PPO at identical hyperparameters on Hopper-v5 (SB3's PPO
    defaults: 1 env, 2048 steps per rollout, minibatch 64, 10 epochs, lr 3e-4, clip 0.2, 64x64 tanh
    networks, GAE 0.95, max grad norm 0.5, std 1 at init; our policy with a 1-step chunk, from scratch).
(b) DPPO at the reference Hopper fine-tuning configuration: 40 envs x 500 chunk steps x Ta 4 =
    80k env steps per iteration, minibatch 50,000 pairs, 5 epochs, K 20 / K' 10, 3x512 denoiser.
(c) Scale-out: trials per hour of the same robosuite sweep with 1 and 2 Ray workers.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from bench.perf import method_throughput
from bench.trial import TrialSpec

SB3_MATCHED = (
    ("init", "scratch"), ("n_envs", "1"), ("n_steps", "2048"), ("batch_size", "64"), ("update_epochs", "10"),
    ("actor_lr", "3e-4"), ("critic_lr", "3e-4"), ("clip", "0.2"), ("gamma", "0.99"), ("gae_lambda", "0.95"),
    ("vf_coef", "0.5"), ("ent_coef", "0.0"), ("max_grad_norm", "0.5"), ("target_kl", "none"),
    ("reward_scaling", "false"), ("std_init", "1.0"), ("std_max", "1.0"), ("critic_dims", "64,64"),
    ("policy.actor_dims", "64,64"), ("policy.actor_activation", "tanh"), ("policy.horizon_steps", "1"),
    ("policy.act_steps", "1"),
)

DPPO_REFERENCE = (("n_envs", "40"), ("n_steps", "500"), ("batch_size", "50000"), ("update_epochs", "5"),
                  ("ft_denoising_steps", "10"), ("policy.denoiser_dims", "512,512,512"),
                  ("policy.denoising_steps", "20"))
HOPPER_ACT_STEPS = 4  # the gym suite's chunk (Ta 4, as the reference's)


def whole_iterations(overrides: tuple, env_steps: int) -> tuple:
    """The overrides with a budget of `env_steps`: a peer's iterations are its reference's whole ones,
    never cut short by the budget it runs under (`smoke`, whose pretraining is the cheapest)."""
    return (*overrides, ("budget.env_steps", str(env_steps)))


def sb3_vs_gaussian_ppo(rollouts: int = 2, n_steps: int = 2048, log=print) -> dict[str, Any]:
    """Whole rollouts of `n_steps` (SB3's 2,048, one env) with their updates, of both, after one warm-up
    rollout each: equal env steps."""
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    torch.set_num_threads(1)
    matched = tuple(kv for kv in SB3_MATCHED if kv[0] != "n_steps") + (("n_steps", str(n_steps)),)
    over = whole_iterations(matched, n_steps * (rollouts + 1))
    ours = method_throughput(TrialSpec("gym", "hopper", "gaussian_ppo", 0, "smoke", over), rollouts)
    model = PPO("MlpPolicy", gym.make("Hopper-v5"), n_steps=n_steps, seed=0, device="cpu", verbose=0)
    model.set_logger(Logger(None, []))  # no /tmp/SB3-<date> folder per learn()
    model.learn(n_steps)  # warm-up rollout + update, as ours had one
    t0, before = time.perf_counter(), model.num_timesteps
    model.learn(n_steps * rollouts, reset_num_timesteps=False)
    sb3_steps = model.num_timesteps - before
    sb3 = sb3_steps / (time.perf_counter() - t0)
    out = {"ours_env_steps_per_s": ours["env_steps_per_s"], "sb3_env_steps_per_s": sb3,
           "ratio": ours["env_steps_per_s"] / sb3, "ours_split_s": ours["split_s"],
           "ours_env_steps": ours["env_steps"], "sb3_env_steps": sb3_steps}
    log(f"Gaussian PPO vs SB3 PPO, Hopper-v5, identical hyperparameters: ours {out['ours_env_steps_per_s']:,.0f} "
        f"vs SB3 {sb3:,.0f} env steps/s (x{out['ratio']:.2f})")
    return out


def dppo_reference_iteration(log=print, device: str = "cpu", shape: tuple = DPPO_REFERENCE) -> dict[str, Any]:
    """One whole DPPO iteration at the reference config (`shape`: a smaller one for tests), fp32 (the
    reference's precision) and with the opt-in bf16 denoiser (policy.precision=bf16), measured one after
    the other in this process on `device`."""
    from bench.numerics import bf16_native

    out, (native, why) = {}, bf16_native()
    cfg = dict(shape)
    planned = int(cfg["n_envs"]) * int(cfg["n_steps"]) * HOPPER_ACT_STEPS
    for precision in ("fp32", "bf16"):
        if precision == "bf16" and device == "cpu" and not native:
            log(f"DPPO, reference Hopper config, bf16: not measured, {why} (bf16 would run slower than fp32)")
            continue
        over = whole_iterations(shape + ((("policy.precision", "bf16"),) if precision == "bf16" else ()), planned)
        r = method_throughput(TrialSpec("gym", "hopper", "dppo", 0, "smoke", over, device=device), iterations=1,
                              warmup=0)
        s = r["split_s"]
        log(f"DPPO, reference Hopper config, {precision} on {device}: {r['wall_s']:.1f} s per iteration of "
            f"{r['chunk_steps'] * r['act_steps']:,} env steps as the reference counts them ({r['env_steps']:,} "
            f"executed, {r['env_steps_per_s']:,.0f}/s): env {s['env']:.1f} s, "
            f"sampling {s['sample']:.1f} s, value pass {s['value']:.1f} s, update {s['update']:.1f} s; "
            f"NFE/env step {r['nfe_per_env_step']:.1f}")
        out[precision] = r
    log("  (the reference implementation's own timing at this config is not measured here; docs/notes/performance.md "
        "has dated side-by-side runs)")
    return out


def scaleout(suite: str = "robosuite", task: str = "Lift", trials: int = 4, log=print) -> dict[str, Any]:
    """Trials per hour for the same smoke sweep with 1 and 2 Ray workers (caches warmed first)."""
    from bench.scheduler import build_grid, run_sweep

    grid = build_grid(suite, [task], ["gaussian_ppo"], trials, "smoke", {})
    with tempfile.TemporaryDirectory() as tmp:
        run_sweep(grid[:1], Path(tmp) / "warm", "serial", log=lambda s: None)  # demos + pretraining cached
        out = {}
        for workers in (1, 2):
            t0 = time.perf_counter()
            run_sweep(grid, Path(tmp) / f"w{workers}", "ray", workers=workers, log=lambda s: None)
            out[workers] = trials / (time.perf_counter() - t0) * 3600
    log(f"scale-out {suite}/{task}: {out[1]:.0f} trials/h with 1 Ray worker, {out[2]:.0f} with 2 "
        f"(x{out[2] / out[1]:.2f})")
    return {"trials_per_hour": out, "ratio": out[2] / out[1]}
