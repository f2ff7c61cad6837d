"""`bench` command line. Every user error is one line on stderr and exit code 2."""

from __future__ import annotations

import json
import math
import os
import signal
import sys
from dataclasses import asdict
from pathlib import Path

from bench.cli_parser import _parser
from bench.errors import UserError


def _positive_int(text: str, what: str) -> int:
    try:
        v = int(text)
    except (TypeError, ValueError):
        raise UserError(f"{what} must be a positive integer, got {text!r}") from None
    if v < 1:
        raise UserError(f"{what} must be a positive integer, got {text!r}")
    return v


def cmd_list(args) -> None:
    from bench.config import BUDGETS
    from bench.overrides import resolve_config
    from bench.plan import schedule
    from bench.registry import METHODS, SUITES

    suites = {}
    for n in SUITES.names():
        s = SUITES.get(n)()
        budgets_here, iterations = {}, {}
        for b in BUDGETS.values():
            eff = SUITES.get(n)().budget(b)
            budgets_here[b.name] = asdict(eff)
            iterations[b.name] = {  # the fewest over the suite's tasks (group methods: a lower bound)
                m: min(schedule(eff.env_steps, METHODS.get(m).env_steps_per_iteration(
                    resolve_config(METHODS.get(m), s, eff, {}), s.spec(t)), eff.eval_every)[0] for t in s.tasks)
                for m in METHODS.names()}
        suites[n] = {"tasks": list(s.tasks), "default_tasks": list(s.default_tasks), "preset_family": s.preset_family,
                     "budgets": budgets_here, "iterations": iterations}
    methods = {}
    for n in METHODS.names():
        m = METHODS.get(n)
        methods[n] = {"policy_family": m.policy_family, "eval_sampler": m.eval_sampler, "config": asdict(m.Config()),
                      "presets": m.presets, "group_resets": m.needs_group_resets}
    budgets = {n: asdict(b) for n, b in BUDGETS.items()}
    if args.json:
        print(json.dumps({"suites": suites, "methods": methods, "budgets": budgets}, indent=2, default=str))
        return
    print("suites:")
    for n, s in suites.items():
        print(f"  {n:10s} tasks: {', '.join(s['tasks'])}\n  {'':10s} default: {', '.join(s['default_tasks'])}")
    print("methods:")
    for n, m in methods.items():
        print(f"  {n:14s} policy: {m['policy_family']:9s} evaluated with: {m['eval_sampler']}")
    print("budgets (env steps per trial and between evaluations, as each suite scales them):")
    for n, b in budgets.items():
        per_suite = ", ".join(f"{sn} {s['budgets'][n]['env_steps']:,} / {s['budgets'][n]['eval_every']:,}"
                              for sn, s in suites.items())
        print(f"  {n:9s} seeds {b['seeds']}: {per_suite}")


def cmd_run(args) -> int:
    from bench.config import BUDGET_MAX, get_budget, parse_sets
    from bench.overrides import resolve_budget
    from bench.registry import METHODS, SUITES
    from bench.runconfig import effective_line, expand_sweeps, merge_run_args, read_run_config
    from bench.scheduler import build_grid, run_sweep

    merge_run_args(args, read_run_config(args.config) if args.config else {})
    suite = SUITES.get(args.suite)()
    get_budget(args.budget)
    sets = parse_sets(args.sets)
    budget = resolve_budget(suite, args.budget, sets)
    methods = METHODS.parse_list(args.methods)
    tasks = suite.resolve_tasks(args.tasks)
    seeds = _positive_int(args.seeds, "--seeds") if args.seeds is not None else budget.seeds
    if seeds > BUDGET_MAX["seeds"]:
        raise UserError(f"--seeds {seeds}: at most {BUDGET_MAX['seeds']:,}")
    if args.json and not args.dry_run:
        raise UserError("--json goes with --dry-run (the plan as JSON); a sweep's results are in --results")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers must be a positive integer, got {args.workers}")
    if args.threads < 1:
        raise UserError(f"--threads must be a positive integer, got {args.threads}")
    if args.gpus_per_trial < 0:
        raise UserError("--gpus-per-trial must be >= 0")
    if args.memory_per_trial is not None and not args.memory_per_trial > 0:
        raise UserError(f"--memory-per-trial must be a positive number of MB, got {args.memory_per_trial:g}")
    from bench.memory import MEMORY_FLOOR_MB

    if args.memory_per_trial is not None and args.memory_per_trial < MEMORY_FLOOR_MB:
        raise UserError(f"--memory-per-trial {args.memory_per_trial:g}: at least {MEMORY_FLOOR_MB} MB; the limit "
                        "counts the whole trial process, whose imports (torch, the simulators, Ray) take ~400 MB "
                        "before any work")
    from bench.device import resolve_device

    resolve_device(args.device, local=not (args.scheduler == "ray" and args.ray_address))  # remote GPUs: theirs
    from bench.curves import parse_loggers

    loggers = parse_loggers(args.log)
    from bench.overrides import config_hash

    grid, seen = [], set()
    for combo in expand_sweeps(args.sweeps):  # one grid per variant ([{}]: no sweep)
        for s in build_grid(args.suite, tasks, methods, seeds, args.budget, {**sets, **combo}, args.threads,
                            args.device, args.memory_per_trial, loggers):
            key = (s.task, s.method, s.seed, config_hash(s))  # a method the swept key leaves alone runs once
            if key not in seen:
                seen.add(key)
                grid.append(s)
    if not args.json:
        print(effective_line(args), flush=True)
    if args.dry_run:
        from bench.plan import format_plan, plan, to_json

        out = plan(grid, Path(args.results), args.workers or (1 if args.scheduler == "serial" else os.cpu_count()))
        print(to_json(out) if args.json else format_plan(out))
        return 0
    suite.check_available()
    if args.gpus_per_trial > 0 and (args.scheduler == "serial" or not args.ray_address):  # this machine's GPUs
        import torch

        if not torch.cuda.is_available():
            raise UserError("--gpus-per-trial > 0 but no CUDA device is available; use --gpus-per-trial 0")
    summary = run_sweep(grid, Path(args.results), args.scheduler, args.workers, args.ray_address,
                        args.gpus_per_trial, log=lambda s: print(s, flush=True))
    if summary.write_error:
        print(f"bench: error: {summary.write_error}", file=sys.stderr, flush=True)
        return 1
    if summary.stopped_by:
        name = signal.Signals(summary.stopped_by).name
        print(f"stopped by {name}: {summary.ran} trials finished ({summary.failed} failed) and saved, "
              f"{summary.not_run} not finished; rerun the same command to resume", flush=True)
        return 128 + int(summary.stopped_by)
    for line in summary.scores:
        print(line)
    print(f"done: {summary.ran} ran, {summary.failed} failed; results in {args.results}/")
    if summary.failed:
        for label in summary.failed_trials:
            print(f"failed: {label}")
        return 1  # a script or CI job can tell: 0 only when every trial it ran is ok
    return 0


def check_output_dir(path: Path, flag: str) -> None:
    """An output directory that exists as a directory and is writable, or can be created: else a UserError."""
    from bench.data import directory_problem

    if (problem := directory_problem(path)) is not None:
        raise UserError(f"{flag} {path}: {problem}; pass a writable directory")


def cmd_report(args) -> None:
    from bench.report import generate

    for d in args.results:
        if not Path(d).is_dir():
            raise UserError(f"results directory {d!r} does not exist; run `bench run` first or pass --results")
    reps = _positive_int(args.reps, "--reps")
    if reps > 1_000_000:  # each interval holds reps resampled statistics in memory
        raise UserError(f"--reps {reps}: at most 1,000,000 (the default 2,000 gives two-digit intervals)")
    try:
        seed = int(args.seed)
    except ValueError:
        raise UserError(f"--seed must be an integer, got {args.seed!r}") from None
    try:
        margin = float(args.margin)
    except ValueError:
        margin = math.nan
    if not (math.isfinite(margin) and 0 < margin <= 100):
        raise UserError(f"--margin must be a number of normalized points in (0, 100], got {args.margin!r}")
    check_output_dir(Path(args.out), "--out")
    try:
        out = generate([Path(d) for d in args.results], Path(args.out), reps=reps, seed=seed, basis=args.scores,
                       margin=margin)
    except OSError as exc:  # read-only or full disk under --out
        raise UserError(f"cannot write the report to {args.out} ({exc.strerror or type(exc).__name__}"
                        f"{': ' + exc.filename if exc.filename else ''}); free space or pass another --out") from None
    files = [out["markdown"], out["html"], out["csv"], out["json"], *out["diagnostics"]]
    print(f"wrote {', '.join(map(str, files))} and {out['figures']}/")


def cmd_merge(args) -> None:
    from bench.merge import merge_dirs

    for d in args.results:
        if not Path(d).is_dir():
            raise UserError(f"results directory {d!r} does not exist")
    check_output_dir(Path(args.into), "--into")
    try:
        added = merge_dirs([Path(d) for d in args.results], Path(args.into))
    except OSError as exc:
        raise UserError(f"cannot write into {args.into} ({exc.strerror or type(exc).__name__}); its table is "
                        "unchanged (written atomically): free space or pass another --into") from None
    print(f"merged {added} new trial(s) into {args.into}")


def cmd_verify(args) -> int:
    from bench.data import cache_dir
    from bench.verify import verify

    if not Path(args.results).is_dir():
        raise UserError(f"results directory {args.results!r} does not exist; pass --results DIR")
    return verify(Path(args.results), cache_dir() if args.cache else None)


def cmd_demos(args) -> None:
    from bench.config import apply_overrides, get_budget, parse_sets
    from bench.data import demo_quality, directory_problem
    from bench.demofiles import write_minari
    from bench.names import safe_name
    from bench.pretrain import PretrainConfig, check_demo_file, get_demos
    from bench.registry import SUITES

    suite = SUITES.get(args.suite)()
    sets = parse_sets(args.set)
    if any(not k.startswith("policy.demo") for k in sets):
        raise UserError("bench demos --set takes policy.demos and policy.demo_obs_keys only")
    cfg = apply_overrides(PretrainConfig(), {k.removeprefix("policy."): v for k, v in sets.items()}, prefix="policy.")
    if args.export:
        fmt, root = args.export
        if fmt != "minari":
            raise UserError(f"bench demos --export {fmt}: the formats are minari")
        if (problem := directory_problem(Path(root))) is not None:
            raise UserError(f"bench demos --export minari {root}: {problem}")
    suite.check_available()
    budget = suite.budget(get_budget(args.budget))
    tasks = suite.resolve_tasks(args.tasks)
    ids = {task: f"diffrl-bench/{safe_name(args.suite)}-{safe_name(task)}-{args.budget}-v0" for task in tasks}
    for task in tasks:  # everything refused before anything is built or written
        if cfg.demos:
            check_demo_file(suite, task, cfg)
        if args.export and (Path(root) / ids[task]).exists():
            raise UserError(f"{Path(root) / ids[task]} exists; remove it or export to another directory")
    for task in tasks:
        episodes, key = get_demos(suite, task, budget.demo_episodes, cfg)
        q = demo_quality(episodes)
        print(f"{args.suite}/{task}: {q['episodes']} episodes, {q['transitions']} transitions, "
              f"return {q['return_mean']:.2f}, success {q['success_rate']:.2f} (hash {key})", flush=True)
        if args.export:
            dataset_id = ids[task]
            out = write_minari(episodes, Path(root).resolve(), dataset_id,
                               f"diffrl-bench's {args.suite}/{task} demonstrations ({args.budget} budget, "
                               f"cache key {key})")
            print(f"wrote {out} (minari.load_dataset({dataset_id!r}) with MINARI_DATASETS_PATH={Path(root).resolve()})",
                  flush=True)


def cmd_perf(args) -> None:
    from bench.config import get_budget, parse_sets
    from bench.perf import run_perf
    from bench.registry import METHODS, SUITES

    suite = SUITES.get(args.suite)()
    suite.check_available()
    get_budget(args.budget)
    methods = METHODS.parse_list(args.methods)
    tasks = suite.resolve_tasks(args.tasks)
    if args.iterations < 1:
        raise UserError(f"--iterations must be a positive integer, got {args.iterations}")
    log = lambda s: print(s, flush=True)  # noqa: E731
    overrides = tuple(sorted(parse_sets(args.sets).items()))
    threads = _positive_int(args.threads, "--threads")
    if args.trial:
        from bench.perf import run_trials

        out = run_trials(args.suite, tasks, methods, args.budget, overrides, log=log, threads=threads)
    else:
        out = run_perf(args.suite, tasks, methods, args.budget, args.iterations, overrides, log=log,
                       threads=threads)
    if args.peers:
        from bench import perf_peers

        out["peers"] = {"sb3": perf_peers.sb3_vs_gaussian_ppo(log=log),
                        "dppo": perf_peers.dppo_reference_iteration(log)}
    if args.scaleout:
        from bench import perf_peers

        out["scaleout"] = perf_peers.scaleout(log=log)
    if args.report_trials > 0:
        from bench.report_timing import time_report

        secs = time_report(args.report_trials)
        out["report_s"] = {"trials": args.report_trials, "seconds": secs}
        log(f"bench report on a synthetic table of {args.report_trials} trials: {secs:.1f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}")


def cmd_eval(args) -> int:
    if args.video:
        from bench.video import select_gl

        select_gl()  # before MuJoCo is imported
    from bench.evaluation import evaluate_policy, official_evaluate_policy

    episodes = None if args.episodes is None else _positive_int(args.episodes, "--episodes")
    try:
        seed = None if args.seed is None else int(args.seed)
    except ValueError:
        raise UserError(f"--seed must be an integer, got {args.seed!r}") from None
    import torch

    torch.set_num_threads(_positive_int(args.threads, "--threads"))  # as the trial did, so that it reproduces
    run = official_evaluate_policy if args.protocol == "official" else evaluate_policy
    out = run(args.policy, args.suite, args.task, episodes, seed)
    if args.video:

        from bench.evaluation import eval_state_ids
        from bench.export import load_policy
        from bench.registry import SUITES
        from bench.video import record

        k = _positive_int(args.video_episodes, "--video-episodes")
        suite = SUITES.get(out["suite"])()
        ids = eval_state_ids(suite.name, out["task"], k)  # the first evaluation states
        made = record(load_policy(args.policy), suite, out["task"], ids, Path(args.video), out["seed"])
        out["videos"] = [{"path": str(p), "frames": n} for p, n in made]
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    line = (f"{out['suite']}/{out['task']}, {out['episodes']} episodes, seed {out['seed']} ({out['protocol']} "
            f"protocol): normalized score {out['normalized_score']:.2f}, success {out['success_rate']:.3f}, "
            f"return {out['return_mean']:.3f}")
    if "trial_final" in out:
        line += ("; identical to the trial's final evaluation" if out["reproduces_trial"] else
                 f"; the trial's final evaluation was {out['trial_final']['normalized_score']:.2f}")
    print(line)
    for v in out.get("videos", []):
        print(f"video: {v['path']} ({v['frames']} frames)")
    return 0


def cmd_check(args) -> int:
    from bench.check import method_checks, run_checks, suite_checks

    name, checks = (args.method, method_checks(args.method)) if args.method else (args.suite, suite_checks(args.suite))
    print(f"bench check {'--method' if args.method else '--suite'} {name}:")
    failed = run_checks(checks)
    print(f"{len(checks) - failed} of {len(checks)} checks passed" + ("" if not failed else "; fix the failures above"))
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    try:
        args = _parser().parse_args(argv)
        handler = {"list": cmd_list, "run": cmd_run, "report": cmd_report, "merge": cmd_merge, "demos": cmd_demos,
                   "perf": cmd_perf, "eval": cmd_eval, "check": cmd_check, "verify": cmd_verify}[args.cmd]
        return handler(args) or 0
    except UserError as exc:
        print(f"bench: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("bench: interrupted; finished trials are saved, rerun the same command to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (`bench list --json | head`): stop quietly, as standard tools do
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's final flush would raise again
        return 141


def entry() -> None:
    """The `bench` console script: main's status as the exit status. A sweep stopped by a signal (130, 143) ends
    with os._exit once its output is flushed: Ray's native signal handlers, installed when Ray started, can abort
    the interpreter's teardown after a SIGTERM (status -6 instead of 143). By then every row is on disk and Ray
    is shut down."""
    rc = main()
    if rc in (130, 143):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    sys.exit(rc)


if __name__ == "__main__":
    entry()
