"""A harness method from scratch beside its stable-baselines3 counterpart on gymnasium Hopper-v5 (gym task
`hopper`), at the same env steps and hyperparameters: `--algo ppo` is gaussian_ppo --set init=scratch vs SB3
PPO, `--algo sac` is sac --set init=scratch vs SB3 SAC. Evaluation every 10,000 env steps on the harness's 10
reset seeds, with the policy mean (SB3: deterministic=True).

    .venv/bin/python scripts/vs_sb3.py --algo ppo [--steps 200000] [--seeds 0,1,2] [--out docs/notes/]
    .venv/bin/python scripts/vs_sb3.py --algo sac --report-only   # rebuild csv/png/md from the saved json

Writes <out>/<algo>-scratch-vs-sb3.{json,csv,png,md} after every run (a partial sweep leaves a report); the
md's Reading section is <out>/<algo>-scratch-vs-sb3.reading.md, written by hand. Serial runs, 1 torch thread.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("RAY_AUTH_MODE", "disabled")
os.environ.setdefault("MPLBACKEND", "Agg")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bench  # noqa: E402, F401 - before torch: the kernels `bench run` pins

# isort: split
import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench.config import BUDGETS, Budget  # noqa: E402
from bench.registry import SUITES  # noqa: E402
from bench.seeding import derive_seed  # noqa: E402
from bench.trial import TrialSpec, build_method, run_trial, versions  # noqa: E402

SUITE, TASK, ENV_ID, EVAL_EVERY, EVAL_EPISODES = "gym", "hopper", "Hopper-v5", 10_000, 10
ONE_ACTION = {"policy.horizon_steps": "1", "policy.act_steps": "1"}  # SB3 acts one step at a time


# read from both code bases: SB3 ppo.py / policies.py; gaussian_ppo, gaussian.py, updates.py, gym.py
PPO_DIFFERENCES = [
    "Init: SB3 orthogonal (gain sqrt(2) hidden, 0.01 policy head, 1 value head); ours PyTorch's default Linear "
    "init (Kaiming-uniform), so our initial action means are larger (see the step-0 evaluations).",
    "Observations: ours maps the fixed box [-10, 10] to [-1, 1] (obs / 10, unclipped; init=scratch has no demos "
    "to take bounds from); SB3 feeds raw observations. Neither normalizes observations by running statistics.",
    "Rewards: ours divides them by a running std of the discounted return (gamma 0.99) and clips to +-10 "
    "(bench.advantage.RunningReturnStd, as CleanRL's NormalizeReward); SB3 uses raw rewards.",
    "Value loss: ours 0.5 * vf_coef * MSE = 0.25 MSE (CleanRL's form); SB3 vf_coef * MSE = 0.5 MSE. Under Adam "
    "this matters only through the joint grad-norm clip.",
    "Adam eps: ours 1e-8 (torch default), SB3 1e-5. Both clip the global grad norm of actor + critic + log-std to 0.5.",
    "Budget end: ours shortens its last rollout to stop at exactly --steps env steps; SB3 collects whole "
    "2,048-step rollouts, so it stops at the next multiple of 2,048.",
    "Equal: 1 env, 2,048-step rollouts, minibatch 64, 10 epochs, constant lr 3e-4, clip 0.2, gamma 0.99, GAE 0.95, "
    "per-minibatch advantage normalisation, no value clipping, no entropy bonus, no target KL, state-independent "
    "log-std (std 1 at init), separate 64x64 tanh actor and critic, joint Gaussian log-prob, actions clipped to "
    "[-1, 1] only at the env, time-limit truncations bootstrapped from V(final obs), evaluation with the mean.",
]


@dataclass(frozen=True)
class Algo:
    method: str  # the harness's method
    label: str  # its legend label
    sb3: str  # the SB3 class
    overrides: tuple  # --set pairs that make our side SB3's settings
    want: dict  # effective settings checked before a run (ours must equal SB3's)
    differences: list  # read from both code bases
    milestones: tuple

    @property
    def name(self) -> str:
        return f"{self.sb3.lower()}-scratch-vs-sb3"


ALGOS = {
    "ppo": Algo(
        "gaussian_ppo", "gaussian_ppo init=scratch", "PPO",
        tuple(sorted({"init": "scratch", "n_envs": "1", "n_steps": "2048", "batch_size": "64", "update_epochs": "10",
                      **ONE_ACTION}.items())),
        {"init": "scratch", "n_envs": 1, "n_steps": 2048, "batch_size": 64, "update_epochs": 10, "clip": 0.2,
         "actor_lr": 3e-4, "critic_lr": 3e-4, "logprob_reduce": "sum", "noise_clip": None, "std_init": 1.0,
         "target_kl": None, "max_grad_norm": 0.5, "grad_clip_scope": "all", "gamma": 0.99, "gae_lambda": 0.95,
         "ent_coef": 0.0, "critic_dims": [64, 64], "critic_activation": "tanh", "actor_dims": [64, 64],
         "actor_activation": "tanh", "squash": False, "horizon_steps": 1, "act_steps": 1, "std": [[1.0] * 3]},
        PPO_DIFFERENCES,
        (50_000, 100_000, 150_000, 200_000)),
    "sac": Algo(
        "sac", "sac init=scratch", "SAC",
        tuple(sorted({"init": "scratch", "n_envs": "1", "n_steps": "1", "utd": "1", "learning_starts": "10000",
                      **ONE_ACTION}.items())),
        {"init": "scratch", "n_envs": 1, "n_steps": 1, "utd": 1.0, "batch_size": 256, "learning_starts": 10_000,
         "lr": 3e-4, "gamma": 0.99, "tau": 0.005, "n_critics": 2, "critic_dims": [256, 256],
         "critic_activation": "relu", "alpha_init": 1.0, "target_entropy": None, "critic_warmup_updates": 0,
         "actor_dims": [256, 256], "actor_activation": "relu", "squash": True, "horizon_steps": 1, "act_steps": 1},
        [
            "Warm-up: both take 10,000 uniform random actions (rl-baselines3-zoo's Hopper learning_starts) before the "
            "first update; SB3 then updates after every env step from step 10,001, ours from the transition after "
            "the 10,000th, one update per transition in both.",
            "Observations: ours maps the fixed box [-10, 10] to [-1, 1] only with demos; init=scratch feeds raw "
            "observations, as SB3.",
            "Init: both PyTorch's default Linear init (SB3's SAC does not use orthogonal init).",
            "Log-std head: both a Linear head on the actor's trunk, clamped to [-20, 2]; ours reads the executed "
            "chunk (here one action), so the two are the same network.",
            "Equal: 1 env, batch 256, buffer 1M, Adam lr 3e-4 for actor, critics and temperature, tau 0.005 every "
            "update, gamma 0.99, 2 critics 256x256 ReLU with the clipped double-Q minimum in the target and the "
            "actor loss, alpha auto from 1.0 with target entropy -3, time-limit truncations bootstrapped, "
            "evaluation with tanh(mean).",
        ],
        (25_000, 50_000, 75_000, 100_000)),
}


def arch(net: torch.nn.Module) -> str:
    return "-".join(f"{m.in_features}x{m.out_features}" if isinstance(m, torch.nn.Linear) else type(m).__name__
                    for m in net.modules() if not list(m.children()))


def run_ours(algo: Algo, seed: int, steps: int) -> dict:
    budget = f"vs-sb3-{steps}"
    BUDGETS[budget] = Budget(budget, steps, EVAL_EVERY, EVAL_EPISODES, 10, 1, 3, {})
    spec = TrialSpec(SUITE, TASK, algo.method, seed, budget, algo.overrides)
    method, ctx = build_method(spec)  # what run_trial builds: check the nets themselves, not just configs
    nets = {name: arch(net) for name, net in method.networks().items()}
    nets["policy"] = arch(ctx.policy.net)
    if algo.method == "gaussian_ppo":
        nets.update(std=method.actor.std().tolist(), std_range=[method.actor.cfg.std_min, method.actor.cfg.std_max])
    opts = [v for v in vars(method).values() if isinstance(v, torch.optim.Optimizer)]
    nets.update(adam_eps=sorted({o.defaults["eps"] for o in opts}),
                n_params=sum(p.numel() for o in opts for g in o.param_groups for p in g["params"]))
    ctx.env.close()
    t0 = time.perf_counter()
    res = run_trial(spec)  # never raises
    wall = time.perf_counter() - t0
    if not res.ok:
        raise RuntimeError(res.error)
    cfg, pol = res.meta["config"], res.meta["policy_settings"]
    print("ours: effective config", json.dumps({"method": cfg, **{k: pol[k] for k in ("gaussian", "chunk")}}),
          "\nours: built nets", json.dumps(nets), flush=True)
    got = {k: list(v) if isinstance(v, tuple) else v for k, v in {**pol["gaussian"], **pol["chunk"], **cfg}.items()}
    bad = {k: (v, got.get(k, nets.get(k))) for k, v in algo.want.items() if got.get(k, nets.get(k)) != v}
    if bad:
        raise RuntimeError(f"effective config differs from SB3's settings (want, got): {bad}")
    rows = [{k: r[k] for k in ("env_steps", "return_mean", "normalized_score")} for r in res.records]
    return {"rows": rows, "wall_s": wall, "eval_s": sum(r.get("eval_s", np.nan) for r in res.records),
            "settings": {"overrides": dict(algo.overrides), "method": cfg, "built": nets,
                         "policy (std_*: BC's; the method resets them)": {k: pol[k] for k in ("gaussian", "chunk")}}}


SB3_SETTINGS = {
    "PPO": ("n_envs n_steps batch_size n_epochs learning_rate clip_range_vf gamma gae_lambda ent_coef vf_coef "
            "max_grad_norm normalize_advantage target_kl", "net_arch ortho_init log_std_init"),
    "SAC": ("n_envs batch_size buffer_size learning_starts learning_rate tau gamma train_freq gradient_steps "
            "ent_coef target_entropy target_update_interval", "net_arch"),
}


def run_sb3(algo: Algo, seed: int, steps: int) -> dict:
    import stable_baselines3
    from stable_baselines3.common.logger import Logger

    from suites.gym import _make, rollout

    suite = SUITES.get(SUITE)()
    eval_seeds = [int(s) for s in derive_seed(SUITE, TASK, "eval") + np.arange(EVAL_EPISODES)]
    t0, t_eval, rows = time.perf_counter(), 0.0, []
    kwargs = {"learning_starts": dict(algo.overrides)["learning_starts"]} if algo.sb3 == "SAC" else {}
    model = getattr(stable_baselines3, algo.sb3)("MlpPolicy", _make(ENV_ID), seed=seed, device="cpu", verbose=0,
                                                 **{k: int(v) for k, v in kwargs.items()})
    model.set_logger(Logger(None, []))

    def evaluate():
        nonlocal t_eval
        te = time.perf_counter()
        rets = np.array([e.rewards.sum() for e in rollout(model, ENV_ID, eval_seeds, None, pool=EVAL_EPISODES)])
        norm = suite.normalized_score(TASK, rets, np.zeros(len(rets), bool))
        rows.append({"env_steps": int(model.num_timesteps), "return_mean": float(rets.mean()),
                     "normalized_score": float(norm.mean())})
        t_eval += time.perf_counter() - te

    evaluate()
    next_eval = EVAL_EVERY
    # PPO: one rollout + update per call; SAC: one evaluation interval per call; the env carries over
    per_call = model.n_steps if algo.sb3 == "PPO" else EVAL_EVERY
    while model.num_timesteps < steps:
        model.learn(per_call, reset_num_timesteps=False)
        if model.num_timesteps >= next_eval or model.num_timesteps >= steps:  # the harness's schedule
            evaluate()
            next_eval = (model.num_timesteps // EVAL_EVERY + 1) * EVAL_EVERY
    p = model.policy
    own, pol = SB3_SETTINGS[algo.sb3]
    settings = {**{k: getattr(model, k) for k in own.split() if hasattr(model, k)},
                **{k: getattr(p, k) for k in pol.split() if hasattr(p, k)},
                **({"clip": model.clip_range(1), "activation": p.activation_fn.__name__} if algo.sb3 == "PPO" else {}),
                "n_params": sum(q.numel() for q in p.parameters()),
                "adam_eps": (getattr(p, "optimizer", None) or p.actor.optimizer).defaults["eps"]}
    return {"rows": rows, "wall_s": time.perf_counter() - t0, "eval_s": t_eval, "settings": settings}


def at(rows: list[dict], step: int) -> dict:
    """The first evaluation at or after `step` (the last one when none is)."""
    return next((r for r in rows if r["env_steps"] >= step), rows[-1])


def cols(run: dict, miles: list[int]) -> np.ndarray:
    """(return, normalized score) at each milestone, then both averaged over the last 5 evaluations."""
    pts = [at(run["rows"], m) for m in miles]
    return np.array([[p["return_mean"], p["normalized_score"]] for p in pts]
                    + [[np.mean([r[k] for r in run["rows"][-5:]]) for k in ("return_mean", "normalized_score")]])


def write_outputs(data: dict, out: Path) -> None:
    runs, algo = data["runs"], ALGOS[data.get("algo", "ppo")]
    NAME = algo.name
    with open(out / f"{NAME}.csv", "w", newline="") as f:
        csv.writer(f).writerows([["impl", "seed", "env_steps", "return_mean", "normalized_score"]] + [
            [run["impl"], run["seed"], r["env_steps"], f"{r['return_mean']:.2f}", f"{r['normalized_score']:.2f}"]
            for run in runs for r in run["rows"]])
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    for impl, color in (("ours", "tab:blue"), ("sb3", "tab:orange")):
        mine = [r for r in runs if r["impl"] == impl]
        for run in mine:
            ax.plot([r["env_steps"] for r in run["rows"]], [r["return_mean"] for r in run["rows"]], color=color,
                    alpha=0.3, lw=1)
        if mine:
            n = min(len(r["rows"]) for r in mine)
            x = np.mean([[r["env_steps"] for r in run["rows"][:n]] for run in mine], 0)
            y = np.mean([[r["return_mean"] for r in run["rows"][:n]] for run in mine], 0)
            label = algo.label if impl == "ours" else f"SB3 {algo.sb3}"
            ax.plot(x, y, color=color, lw=2.5, label=f"{label} (mean of {len(mine)} seeds; thin: per seed)")
    ax.set(xlabel="env steps", ylabel=f"eval return (mean of {EVAL_EPISODES} deterministic episodes)",
           title=f"{ENV_ID}: {algo.sb3} from scratch, ours vs SB3")
    ax.grid(alpha=0.3), ax.legend(loc="upper left")
    fig.tight_layout(), fig.savefig(out / f"{NAME}.png", dpi=120), plt.close(fig)
    write_md(data, out)


def write_md(data: dict, out: Path) -> None:
    runs, steps, algo = data["runs"], data["steps"], ALGOS[data.get("algo", "ppo")]
    NAME = algo.name
    miles = [m for m in algo.milestones if m <= steps] or [steps]
    L = [f"# {algo.sb3} from scratch: `{algo.method} --set init=scratch` vs stable-baselines3 {algo.sb3} on {ENV_ID}",
         "",
         f"- Date: {data['date']}", f"- Machine: {data['machine']}",
         f"- Command: `{data['command']}`", f"- Versions: {json.dumps(data['versions'])}",
         f"- Budget: {steps:,} env steps per run, seeds {data['seeds']}; evaluation every {EVAL_EVERY:,} env steps "
         f"(first iteration at or past each multiple) on {EVAL_EPISODES} deterministic (policy-mean) episodes "
         f"from the harness's reset seeds `derive_seed('gym', 'hopper', 'eval') + i` = "
         f"{data['eval_seeds'][0]}..{data['eval_seeds'][-1]} (`env.reset(seed=...)`), plus step 0.",
         "- Normalized score: D4RL-style, 100 (R - (-20.27)) / (3234.3 - (-20.27)) (suites/gym.py).", "",
         f"![curves]({NAME}.png)", "", "## Return at milestones",
         "", "Each cell: return (normalized score) of the first evaluation at or past the milestone, at env steps "
         + str({i: [at(r["rows"], m)["env_steps"] for m in miles] for i, r in {r["impl"]: r for r in runs}.items()})
         + "; std across seeds (population).", ""]
    header = ["impl", "seed", *[f"{m // 1000}k" for m in miles], "mean of last 5 evals"]
    L += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for impl in ("ours", "sb3"):
        mine = [r for r in runs if r["impl"] == impl]
        for run in mine:
            L.append(f"| {impl} | {run['seed']} | "
                     + " | ".join(f"{r:.0f} ({n:.1f})" for r, n in cols(run, miles)) + " |")
        if mine:
            c = np.array([cols(r, miles) for r in mine])  # (seeds, columns, 2)
            L.append(f"| **{impl} mean ± std** | {len(mine)} seeds | " + " | ".join(
                f"**{m:.0f}** ± {sd:.0f} ({n:.1f})" for m, sd, n in zip(c[..., 0].mean(0), c[..., 0].std(0),
                                                                       c[..., 1].mean(0))) + " |")
    L += ["", "## Wall time (2-core CPU shared with other jobs, 1 torch thread, evaluations included)", "",
          "| impl | seed | env steps | wall s | of which evaluation s |", "|---|---|---|---|---|"]
    for run in runs:
        L.append(f"| {run['impl']} | {run['seed']} | {run['rows'][-1]['env_steps']:,} | {run['wall_s']:.0f} | "
                 f"{run['eval_s']:.0f} |")
    for impl, sets in {r["impl"]: r["settings"] for r in runs}.items():
        L += ["", f"## Settings: {impl}", ""] + [f"- `{k}`: `{json.dumps(v, default=str)}`" for k, v in sets.items()]
    reading = out / f"{NAME}.reading.md"
    L += ["", "## Known differences between the two sides", ""] + [f"- {d}" for d in algo.differences] + [
        "", "## Reading", "", reading.read_text().strip() if reading.exists() else "(not written yet)", ""]
    (out / f"{NAME}.md").write_text("\n".join(L))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algo", choices=sorted(ALGOS), default="ppo")
    ap.add_argument("--steps", type=int, default=0, help="env steps per run (default: the last milestone)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--out", default="docs/notes/")
    ap.add_argument("--report-only", action="store_true", help="rebuild csv/png/md from the saved json")
    ap.add_argument("--resume", action="store_true", help="keep the saved json's finished runs of this command")
    args = ap.parse_args()
    algo = ALGOS[args.algo]
    args.steps = args.steps or algo.milestones[-1]
    out, path = Path(args.out), Path(args.out) / f"{algo.name}.json"
    out.mkdir(parents=True, exist_ok=True)
    if args.report_only:
        return write_outputs(json.loads(path.read_text()), out)
    torch.set_num_threads(1)
    cpu = next((ln.split(":", 1)[1].strip() for ln in subprocess.run(["lscpu"], capture_output=True, text=True)
                .stdout.splitlines() if ln.startswith("Model name")), platform.processor())
    data = {"date": subprocess.run(["date"], capture_output=True, text=True).stdout.strip(),
            "machine": f"{cpu}, {os.cpu_count()} cores ({platform.machine()}, {platform.system()})",
            "command": " ".join([".venv/bin/python", *sys.argv]), "algo": args.algo, "steps": args.steps,
            "seeds": [int(s) for s in args.seeds.split(",")],
            "eval_seeds": [int(derive_seed(SUITE, TASK, "eval") + i) for i in range(EVAL_EPISODES)],
            "versions": {**versions(), "stable-baselines3": __import__("stable_baselines3").__version__}, "runs": []}
    if path.exists() and args.resume:  # keep the runs of the same command that finished
        kept = json.loads(path.read_text())
        if (kept.get("algo", "ppo"), kept["steps"]) == (args.algo, args.steps):
            data["runs"] = [r for r in kept["runs"] if r["seed"] in data["seeds"]]
    for seed in data["seeds"]:  # interleaved, so a partial sweep compares like with like
        for impl in ("ours", "sb3"):
            if any((r["impl"], r["seed"]) == (impl, seed) for r in data["runs"]):
                continue
            print(f"== {impl} seed {seed}: {args.steps} env steps", flush=True)
            run = {"impl": impl, "seed": seed, **(run_ours if impl == "ours" else run_sb3)(algo, seed, args.steps)}
            print(f"== {impl} seed {seed}: return {run['rows'][-1]['return_mean']:.0f} at "
                  f"{run['rows'][-1]['env_steps']} steps, {run['wall_s']:.0f} s", flush=True)
            data["runs"].append(run)
            path.write_text(json.dumps(data, indent=1, default=str))
            write_outputs(data, out)


if __name__ == "__main__":
    main()
