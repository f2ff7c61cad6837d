"""`bench`'s arguments: every command's options, each option's default in `--help`, each command's examples."""

from __future__ import annotations

import argparse

from bench.errors import UserError


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Each option's default after its help (where it has one the help does not already state); the
    examples epilog kept as written."""

    def _get_help_string(self, action):
        text = action.help or ""
        if action.default not in (None, False, [], argparse.SUPPRESS) and "default" not in text:
            text += " (default: %(default)s)"
        return text


EXAMPLES = {
    "list": ["bench list", "bench list --json"],
    "run": ["bench run --suite metaworld --methods grpo,dppo",
            "bench run --suite toy --methods dppo,grpo --seeds 2 --dry-run",
            "bench run --suite gym --tasks hopper --methods dppo --set dppo.actor_lr=3e-5",
            "bench run --config configs/leaderboard-quick.toml --seeds 1"],
    "merge": ["bench merge --results results-a results-b --into results"],
    "verify": ["bench verify", "bench verify --results results/leaderboard --cache"],
    "report": ["bench report", "bench report --results results results-gpu --out reports --scores own"],
    "perf": ["bench perf --suite metaworld --tasks reach-v3",
             "bench perf --trial --suite metaworld --tasks reach-v3 --methods dppo --budget standard"],
    "demos": ["bench demos --suite metaworld --tasks pick-place-v3",
              "bench demos --suite metaworld --tasks pick-place-v3 --export minari ~/datasets",
              "bench demos --suite metaworld --tasks pick-place-v3 --set policy.demos=minari:~/datasets/mine"],
    "check": ["bench check --method my_method", "bench check --suite my_suite"],
    "eval": ["bench eval --policy results/policies/<trial>-<hash>.pt",
             "bench eval --policy FILE --protocol official --video results/videos"],
}


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("diffrl-bench")
    except PackageNotFoundError:
        return "unknown (not installed)"


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):  # argparse's own errors: one line, exit 2
        raise UserError(f"{message} (see `{self.prog} --help`)")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="bench", description="Benchmark RL fine-tuning methods for diffusion policies.")
    p.add_argument("--version", action="version", version=f"bench (diffrl-bench) {package_version()}")
    sub = p.add_subparsers(dest="cmd", parser_class=_Parser, required=True)

    ls = sub.add_parser("list", help="suites, tasks, methods and budgets")
    ls.add_argument("--json", action="store_true")

    run = sub.add_parser("run", help="run a sweep (resumes an existing results directory)")
    run.add_argument("--config", default=None, metavar="FILE",
                     help="a TOML file with these flags' values and a [set] table (flags given here win)")
    run.add_argument("--suite", default=None, help="required, here or in --config: toy, gym, metaworld, robosuite")
    run.add_argument("--tasks", default=None, help="a,b or all (default: the suite's default tasks)")
    run.add_argument("--methods", default=None, help="required, here or in --config: m1,m2 or all")
    run.add_argument("--seeds", default=None, help="number of seeds (default: the budget's)")
    run.add_argument("--budget", default=None, help="smoke, quick, standard or paper (default: quick)")
    run.add_argument("--results", default=None, help="results directory (default: results)")
    run.add_argument("--workers", type=int, default=None, help="concurrent trials (default: CPU count)")
    run.add_argument("--ray-address", default=None, help="join this Ray cluster (default: start a local one)")
    run.add_argument("--scheduler", default=None, choices=["ray", "serial"], help="(default: ray)")
    run.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                     help="override a setting: key (every method that has it), method.key, policy.key or budget.key")
    run.add_argument("--sweep", dest="sweeps", action="append", default=[], metavar="KEY=a,b,c",
                     help="run each value as its own variant (a --set key; repeat for a grid of them)")
    run.add_argument("--threads", type=int, default=None, help="torch threads per trial (default: 1)")
    run.add_argument("--gpus-per-trial", type=float, default=0.0, help="GPUs each trial reserves (default: 0)")
    run.add_argument("--memory-per-trial", type=float, default=None, metavar="MB",
                     help="resident-memory limit of each trial's process: a trial over it becomes a failed row "
                          "(with Ray also a scheduling reservation)")
    run.add_argument("--device", default=None,
                     help="where each trial's networks run: auto (cuda when available; the default), cpu, cuda, "
                          "cuda:N")
    run.add_argument("--log", action="append", default=[], metavar="LOGGER",
                     help="stream per-iteration metrics: tensorboard, wandb (offline unless WANDB_MODE says), csv; "
                          "repeat or comma-separate for several; under <results>/logs/<trial>/")
    run.add_argument("--dry-run", action="store_true",
                     help="print the plan (trials, iterations, evaluation points, estimated time); run nothing")
    run.add_argument("--json", action="store_true", help="with --dry-run: the plan as JSON")

    mrg = sub.add_parser("merge", help="merge results directories into one (e.g. sweeps run apart)")
    mrg.add_argument("--results", nargs="+", required=True, metavar="DIR", help="directories to merge from")
    mrg.add_argument("--into", required=True, metavar="DIR", help="the directory that receives their trials")
    rep = sub.add_parser("report", help="regenerate the leaderboard from results")
    rep.add_argument("--results", nargs="+", default=["results"], metavar="DIR",
                     help="one or more results directories, merged into one leaderboard")
    rep.add_argument("--out", default="reports")
    rep.add_argument("--scores", default="common", choices=("common", "own"),
                     help="rank under each family's common evaluation sampler (default) or each method's own")
    rep.add_argument("--reps", default="2000", help="bootstrap replicates per interval (default 2000)")
    rep.add_argument("--seed", default="0", help="seed of the bootstrap resampling (default 0)")
    rep.add_argument("--margin", default="5", help="equivalence margin of a 'similar' verdict, in normalized "
                                                   "points (TOST; default 5)")

    perf = sub.add_parser("perf", help="throughput benchmark: env ceiling vs fine-tuning speed per method")
    perf.add_argument("--suite", default="toy")
    perf.add_argument("--tasks", default=None)
    perf.add_argument("--methods", default="all")
    perf.add_argument("--budget", default="quick", help="sets the rollout size of every method")
    perf.add_argument("--iterations", type=int, default=2)
    perf.add_argument("--threads", default="1", help="torch threads of each measured job (default: 1, as a "
                      "sweep's trial; a different count may change results in the last bits)")
    perf.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    perf.add_argument("--json", default=None, help="also write the numbers to this file")
    perf.add_argument("--trial", action="store_true",
                      help="one whole trial per task and method at --budget, evaluations included, and its split")
    perf.add_argument("--peers", action="store_true", help="also: Gaussian PPO vs SB3 PPO, DPPO reference config")
    perf.add_argument("--scaleout", action="store_true", help="also: robosuite trials/hour with 1 vs 2 Ray workers")
    perf.add_argument("--report-trials", type=int, default=1000, help="synthetic trials for the report timing")

    dem = sub.add_parser("demos", help="build and cache demonstrations, print their quality; export them")
    dem.add_argument("--suite", required=True)
    dem.add_argument("--tasks", default=None)
    dem.add_argument("--budget", default="quick")
    dem.add_argument("--set", action="append", default=[], metavar="policy.demos=minari:DIR",
                     help="a demonstration file in place of the suite's own (policy.demos, policy.demo_obs_keys)")
    dem.add_argument("--export", nargs=2, metavar=("FORMAT", "DIR"), default=None,
                     help="also write them as a dataset under DIR; FORMAT: minari (loads with "
                          "MINARI_DATASETS_PATH=DIR)")

    chk = sub.add_parser("check", help="run the contract checks on a method or a suite (yours or in the tree)")
    what = chk.add_mutually_exclusive_group(required=True)
    what.add_argument("--method", default=None, help="a registered method's name")
    what.add_argument("--suite", default=None, help="a registered suite's name")

    ver = sub.add_parser("verify", help="check every file of a results directory (and the cache) against its "
                                        "checksum; exit 1 on any mismatch")
    ver.add_argument("--results", default="results", metavar="DIR", help="the results directory (default results)")
    ver.add_argument("--cache", action="store_true",
                     help="also the cache: pretrained policies and demonstrations (default: off)")

    ev = sub.add_parser("eval", help="evaluate an exported policy (<results>/policies/*.pt)")
    ev.add_argument("--policy", required=True, metavar="FILE")
    ev.add_argument("--suite", default=None, help="default: the policy's own")
    ev.add_argument("--task", default=None, help="default: the policy's own")
    ev.add_argument("--episodes", default=None, help="default: the trial's evaluation episodes")
    ev.add_argument("--seed", default=None, help="noise seed (default: the trial's seed)")
    ev.add_argument("--protocol", default="bench", choices=["bench", "official"])
    ev.add_argument("--threads", default="1", help="torch threads (default 1, as trials run: another count "
                                                   "changes the last bits of the policy's sums)")
    ev.add_argument("--video", default=None, metavar="DIR",
                    help="also render the first evaluation episodes offscreen to DIR as MP4 "
                         "(<results>/videos/ is linked by bench report)")
    ev.add_argument("--video-episodes", default="3", metavar="K")
    ev.add_argument("--json", action="store_true")
    for name, parser in sub.choices.items():
        parser.epilog = "examples:\n" + "\n".join(f"  {line}" for line in EXAMPLES[name])
    return p
