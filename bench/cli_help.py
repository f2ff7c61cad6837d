"""The text of `bench --help`: each option's default, and each command's examples."""

from __future__ import annotations

import argparse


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
