"""Crosses tasks x methods x seeds into trials and runs the missing ones, serially or on Ray.
The driver writes every finished trial to the results table at once, so a killed sweep loses at most
the trials in flight, and a rerun of the same command resumes."""

from __future__ import annotations

import errno
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from bench import reaper
from bench import results as res
from bench.checkpoint import checkpoint_path
from bench.curves import curves_frame, load_curves, merge_curves, write_curves
from bench.data import check_cache_dir
from bench.errors import UserError
from bench.overrides import config_hash, validate_spec
from bench.spec import SweepSummary, TrialResult, TrialSpec
from bench.trial import run_trial


def git_revision() -> str:
    here = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "-C", str(here), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                             text=True, timeout=5)
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


def build_grid(suite: str, tasks: list[str], methods: list[str], seeds: int, budget: str,
               overrides: dict[str, str], threads: int = 1, device: str = "cpu",
               memory_mb: float | None = None, log: tuple[str, ...] = ()) -> list[TrialSpec]:
    if seeds < 1:
        raise UserError(f"--seeds must be a positive integer, got {seeds}")
    grid = [TrialSpec(suite, t, m, s, budget, tuple(sorted(overrides.items())), threads, device, memory_mb=memory_mb,
                      log=log)
            for t in tasks for m in methods for s in range(seeds)]
    for spec in grid:
        validate_spec(spec)
    _check_overrides_used(grid, overrides)
    return grid


def _check_overrides_used(grid: list[TrialSpec], overrides: dict[str, str]) -> None:
    """An unprefixed --set key that no selected method has is a typo: fail before anything runs."""
    from dataclasses import fields

    from bench.registry import METHODS

    methods = {s.method for s in grid}
    have = {f.name for m in methods for f in fields(METHODS.get(m).Config)}
    for key in overrides:
        head, _, rest = key.partition(".")
        if not rest and key not in have:
            import difflib

            close = difflib.get_close_matches(key, have, n=1)
            raise UserError(f"--set {key}: no selected method ({', '.join(sorted(methods))}) has this setting"
                            + (f"; did you mean {close[0]!r}?" if close else "; see `bench list --json`"))
        if rest and head not in methods and head not in ("policy", "budget"):
            raise UserError(f"--set {key}: {head!r} is not a selected method; prefix with one of "
                            f"{', '.join(sorted(methods))}, 'policy' or 'budget'")
        if rest and head in methods:
            mine = {f.name for f in fields(METHODS.get(head).Config)}
            if rest not in mine:
                import difflib

                close = difflib.get_close_matches(rest, mine, n=1)
                raise UserError(f"--set {key}: method {head!r} has no setting {rest!r}"
                                + (f"; did you mean '{head}.{close[0]}'?" if close else "; see `bench list --json`"))


class StopRequest:
    """SIGINT / SIGTERM during a sweep: the first one asks the sweep to stop (no new trials, running
    ones cancelled with their checkpoints kept, finished rows kept); a second one stops at once.
    `interrupt_first`: the first signal also raises KeyboardInterrupt (serial sweeps run their
    trial in this process, so stopping means interrupting it)."""

    def __init__(self, interrupt_first: bool = False):
        self.signum: int | None = None
        self.interrupt_first = interrupt_first
        self._saved: dict[int, Any] = {}

    def _handle(self, signum, frame):
        first = self.signum is None
        self.signum = self.signum or signum
        if not first or self.interrupt_first:
            raise KeyboardInterrupt

    def install(self) -> StopRequest:
        """Take SIGINT / SIGTERM; installing again (after a library replaced a handler) keeps the first
        saved handlers, which `restore` puts back."""
        if threading.current_thread() is threading.main_thread():  # signals only reach the main thread
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous = signal.signal(sig, self._handle)
                self._saved.setdefault(sig, previous)
        return self

    def restore(self) -> None:
        for sig, handler in self._saved.items():
            signal.signal(sig, handler)
        self._saved.clear()


class WriteFailed(Exception):
    """Results could not be written (no space, a read-only or unwritable directory): the sweep stops,
    nothing written is lost."""


@dataclass
class Progress:
    """The sweep's progress line. The ETA comes from the plan (`bench.plan`: each trial's seconds from
    measured speeds, plus the shared pretrained policies still to build), scaled by how the finished
    work compared with its estimate; without estimates, from the mean seconds per finished trial."""

    total: int
    done: int = 0
    failed: int = 0
    running: int = 0
    t0: float = 0.0
    workers: int = 1
    estimates: dict[str, float | None] = field(default_factory=dict)  # trial label -> seconds
    builds: list[tuple[Path, float | None]] = field(default_factory=list)  # cache entry, seconds
    finished: list[str] = field(default_factory=list)

    def eta(self) -> float:
        elapsed = time.time() - self.t0
        left = [self.estimates.get(k) for k in self.estimates if k not in self.finished]
        pending = [s for p, s in self.builds if not p.exists()]
        if not self.estimates or None in left or any(s is None for _, s in self.builds):
            return elapsed / max(len(self.finished), 1) * (self.total - len(self.finished))
        built = sum(s for p, s in self.builds if p.exists())
        spent = sum(self.estimates[k] or 0.0 for k in self.finished) + built
        scale = min(max(elapsed * self.workers / spent, 0.25), 4.0) if spent > 0 else 1.0
        return (sum(left) + sum(pending)) * scale / self.workers

    def line(self, label: str, status: str, secs: float) -> str:
        """`label`: the trial's name, its variant's settings in brackets (its key among the estimates)."""
        self.finished.append(label)
        finished = self.done + self.failed
        self.running = min(self.workers, self.total - finished)
        return (f"[{finished}/{self.total} | {self.done} ok, {self.failed} failed, {self.running} running | "
                f"ETA {self.eta():,.0f}s] {label} {status} ({secs:.1f}s)")


def run_sweep(grid: list[TrialSpec], results_dir: Path, scheduler: str = "ray", workers: int | None = None,
              ray_address: str | None = None, gpus_per_trial: float = 0.0, log=print) -> SweepSummary:
    results_dir = Path(results_dir).resolve()
    check_cache_dir()  # these before the results directory is created
    if scheduler == "ray" and ray_address:
        probe_address(ray_address)
    res.check_writable(results_dir)
    with res.ResultsLock(results_dir):
        table, curves = res.load(results_dir), load_curves(results_dir)
        done_ids = res.completed_ids(table)
        ckpt_dir = str(results_dir / ".checkpoints")
        grid = [replace(s, checkpoint_dir=ckpt_dir, log_dir=str(results_dir / "logs") if s.log else "",
                        export_dir=str(results_dir / "policies")) for s in grid]
        hashes = {s: config_hash(s) for s in grid}
        ids = {s: res.trial_id({**s.__dict__, "config_hash": hashes[s]}) for s in grid}
        todo = [s for s in grid if ids[s] not in done_ids]
        log(f"{len(grid)} trials: {len(grid) - len(todo)} already done, {len(todo)} to run "
            f"({scheduler}) -> {results_dir}")
        if not todo:
            return SweepSummary(len(grid), scores=start_to_final(table, set(ids.values())))
        rev = git_revision()
        prog = _progress(todo, results_dir, 1 if scheduler == "serial" else (workers or os.cpu_count() or 1))

        failed_trials: list[str] = []
        write_error = ""

        def on_result(result: TrialResult):
            nonlocal table, curves
            ok = result.ok
            stamp = datetime.now(UTC).isoformat(timespec="seconds")
            merged = res.merge(table, res.records_to_frame(result, hashes[result.spec], stamp))
            key = {k: getattr(result.spec, k) for k in ("suite", "task", "method", "seed", "budget")}
            key["config_hash"] = hashes[result.spec]
            merged_curves = merge_curves(curves, curves_frame(key, res.trial_id(key), result.curve))
            try:
                # curves first: killed between the two, the trial is not done and its rerun replaces its curve
                write_curves(results_dir, merged_curves)
                res.write(results_dir, merged)
            except OSError as exc:
                full = exc.errno in (errno.ENOSPC, errno.EDQUOT)
                ckpt = checkpoint_path(result.spec, hashes[result.spec])
                kept = (f"{result.spec.label} keeps its checkpoint" if ckpt is not None and ckpt.exists()
                        else f"{result.spec.label} will run again")
                what = "no space left" if full else f"{exc.strerror or type(exc).__name__} (errno {exc.errno})"
                raise WriteFailed(f"{what} writing {results_dir / res.RESULTS_FILE}: the {prog.done + prog.failed} "
                                  f"trials finished before are saved, {kept}; "
                                  f"{'free space' if full else 'make the directory writable'} and rerun the same "
                                  "command to resume") from None
            # counted only once its rows are on disk: a stop's line says what is saved
            table, curves = merged, merged_curves
            if not ok:
                failed_trials.append(result.spec.label)
            prog.done += ok
            prog.failed += not ok
            ckpt = checkpoint_path(result.spec, hashes[result.spec])
            if ckpt is not None:
                ckpt.unlink(missing_ok=True)  # only after its rows are safely on disk
            secs = result.seconds if math.isfinite(result.seconds) else 0.0
            status = f"ok, score {score_change(result.records)}" if ok else f"FAILED: {result.first_error_line}"
            if result.resumed_at is not None:
                status += f", resumed from its checkpoint at env step {result.resumed_at}"
            if result.meta.get("attempts", 1) > 1:
                status += f", attempt {result.meta['attempts']}"
            variant, spec = result.meta.get("variant", ""), result.spec
            label = spec.label.replace(f"/{spec.method}/", f"/{spec.method}[{variant}]/") if variant else spec.label
            log(prog.line(label, status, secs))

        if scheduler not in ("serial", "ray"):
            raise UserError(f"unknown scheduler {scheduler!r}; accepted: ray, serial")
        stop = StopRequest(interrupt_first=scheduler == "serial")
        # before Ray is imported and started, which take seconds: a KeyboardInterrupt raised inside them
        # can be caught there, and the sweep ran on (a Ctrl-C 2.5 s after `bench run` started); the
        # handler records the signal instead of raising
        stop.install()
        try:
            if scheduler == "serial":
                for spec in todo:
                    prog.running = 1
                    on_result(run_trial(spec, rev))
            else:
                _run_ray(todo, rev, workers, ray_address, gpus_per_trial, on_result, prog, stop)
        except KeyboardInterrupt:
            stop.signum = stop.signum or signal.SIGINT
        except WriteFailed as exc:
            write_error = str(exc)
        finally:
            stop.restore()
        return SweepSummary(len(grid), prog.done + prog.failed, prog.failed, failed_trials, stop.signum,
                            len(todo) - prog.done - prog.failed, write_error, start_to_final(table, set(ids.values())))


def score_change(records: list[dict[str, Any]]) -> str:
    """A trial's evaluations -> "start -> final" of its normalized score."""
    return f"{records[0]['normalized_score']:.1f} -> {records[-1]['normalized_score']:.1f}"


def start_to_final(table, ids: set[str]) -> list[str]:
    """The sweep's finished trials (`ids` in the results table) -> the lines of a closing table: per
    (suite, task, method), the mean normalized score over seeds at env step 0 and at the final
    evaluation, each seed's beside it (a summary to read, not a test: `bench report` has the statistics)."""
    df = table[table["trial_id"].isin(ids) & (table["status"] == "ok")].sort_values(["trial_id", "eval_index"])
    if not len(df):
        return []
    df = df.assign(method=res.method_labels(df))
    ends = df.groupby("trial_id").agg(suite=("suite", "first"), task=("task", "first"), method=("method", "first"),
                                      seed=("seed", "first"), start=("normalized_score", "first"),
                                      final=("normalized_score", "last"))
    lines = ["normalized score, env step 0 -> final evaluation (mean over seeds; each seed's in brackets):"]
    for (suite, task, method), g in ends.sort_values("seed").groupby(["suite", "task", "method"], sort=True):
        seeds = ", ".join(f"{a:.1f} -> {b:.1f}" for a, b in zip(g["start"], g["final"]))
        lines.append(f"  {suite}/{task:<18s} {method:<14s} {len(g)} seed{'s' if len(g) > 1 else ' '}  "
                     f"{g['start'].mean():5.1f} -> {g['final'].mean():5.1f}  ({seeds})")
    return lines


def _progress(todo: list[TrialSpec], results_dir: Path, workers: int) -> Progress:
    from bench.plan import plan

    try:
        p = plan(todo, results_dir, workers)
        estimates = {f"{t['suite']}/{t['task']}/{t['method']}{f'[{v}]' if (v := t['variant']) else ''}/seed{t['seed']}":
                     t["estimated_s"] for t in p["trials"]}
        builds = [(Path(b["path"]), b["estimated_s"]) for b in p["pretraining"]]
    except Exception:  # an estimate must never stop a sweep
        estimates, builds = {}, []
    return Progress(len(todo), t0=time.time(), workers=workers, estimates=estimates, builds=builds)


def probe_address(address: str, timeout: float = 3.0) -> None:
    """Fail in seconds, not after Ray's minute of retries, when nothing listens at host:port."""
    import socket

    if address in ("auto", "local"):
        return
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise UserError(f"--ray-address {address!r} is not HOST:PORT (or ray://HOST:PORT, or auto)")
    hosts = [host]
    if host in ("localhost", "127.0.0.1", "::1"):  # Ray connects to the node's own IP for these
        try:
            import ray.util

            hosts.append(ray.util.get_node_ip_address())
        except Exception:
            pass
    for h in hosts:
        try:
            socket.create_connection((h, int(port)), timeout=timeout).close()
            return
        except OSError:
            continue
    raise UserError(f"cannot reach Ray cluster at --ray-address {address} (nothing listens there); "
                    "check the address or omit it to start a local instance")


def _run_ray(todo, rev, workers, address, gpus, on_result, prog, stop: StopRequest, max_retries: int = 2):
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    if not sys.stderr.isatty():  # no colour codes in a redirected log
        os.environ.setdefault("RAY_COLOR_PREFIX", "0")
    try:
        import ray
    except ImportError:
        raise UserError("the ray scheduler needs the 'ray' package; install it or pass --scheduler serial") from None
    started = not ray.is_initialized()
    # a local instance's processes end with this one even when it is killed (bench.reaper)
    watchdog = reaper.start() if started and not address else None
    try:
        if started and not _init_ray(ray, address, workers, stop):
            return  # a SIGTERM while Ray started: nothing submitted
        stop.install()  # again after ray.init, which installs its own SIGTERM handler
        avail = ray.cluster_resources()
        if gpus > 0 and avail.get("GPU", 0) < gpus:
            raise UserError(f"--gpus-per-trial {gpus} requested but the Ray cluster has {avail.get('GPU', 0)} GPUs; "
                            "use --gpus-per-trial 0 on CPU-only machines")
        # Retries are the driver's, not Ray's, so that each is counted and recorded with the trial.
        # run_trial never raises: an exception here means the worker process or its node died; the
        # retry resumes from the trial's last checkpoint when the checkpoint directory is shared.
        memory = {"memory": int(todo[0].memory_mb * 2**20)} if todo[0].memory_mb else {}
        if memory and avail.get("memory", 0) < memory["memory"]:  # else Ray would wait forever
            raise UserError(f"--memory-per-trial {todo[0].memory_mb:g} MB is more than the Ray cluster offers "
                            f"({avail.get('memory', 0) / 2**20:,.0f} MB); lower it")
        remote = ray.remote(num_cpus=todo[0].threads, num_gpus=gpus, max_retries=0, **memory)(run_trial)
        if stop.signum is not None:  # stopped while Ray started: nothing submitted
            return
        pending = {remote.remote(spec, rev): (spec, 1) for spec in todo}
        prog.running = min(len(todo), int(avail.get("CPU", 1)))
        while pending:
            # a short timeout: the driver wakes to notice a stop request within a second
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            if stop.signum is not None and not ready:
                for ref in pending:  # running trials stop here; their last checkpoints stay on disk
                    ray.cancel(ref, force=True)
                return
            for ref in ready:
                spec, attempt = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:
                    if stop.signum is not None:  # stopping (a terminal's Ctrl-C also reaches the workers)
                        continue
                    if isinstance(exc, ray.exceptions.OutOfMemoryError):  # a retry would only be killed again
                        result = TrialResult.failed(spec, "killed by Ray's memory monitor (the node ran out of "
                                                    "memory); lower the workers or set --memory-per-trial: "
                                                    f"{exc}")
                        result.meta["attempts"] = attempt
                        on_result(result)
                        continue
                    if attempt <= max_retries:
                        pending[remote.remote(spec, rev)] = (spec, attempt + 1)
                        continue
                    result = TrialResult.failed(spec, f"worker lost {attempt} times; last: "
                                                f"{type(exc).__name__}: {exc}")
                result.meta["attempts"] = attempt
                on_result(result)
    finally:
        if started:  # also after an interrupted start: shutdown kills whatever processes this driver started
            ray.shutdown()
        if watchdog is not None:
            watchdog.stand_down()


def _init_ray(ray, address: str | None, workers: int | None, stop: StopRequest) -> bool:
    """Start (or join) Ray -> False when a SIGTERM arrived meanwhile. ray.init installs a SIGTERM handler that
    exits the process (status 15, no message) until `stop` takes the signal back: that exit is turned into a
    stop request, so the sweep ends as every stopped sweep does (143, the usual line)."""
    # workers' output reaches the driver: their progress lines (experts, demos, pretraining)
    kwargs = {"include_dashboard": False, "log_to_driver": True, "configure_logging": False}
    try:
        if address:  # run_sweep probed it
            try:
                ray.init(address=address, **kwargs)
            except Exception as exc:
                raise UserError(f"cannot reach Ray cluster at --ray-address {address} ({type(exc).__name__}); "
                                "check the address or omit it to start a local instance") from None
        else:
            # "local": a private instance, never another user's cluster found in /tmp/ray
            ray.init(address="local", num_cpus=workers or os.cpu_count(), **kwargs)
    except SystemExit as exc:
        if exc.code != signal.SIGTERM:
            raise
        stop.signum = stop.signum or signal.SIGTERM
        return False
    return True

