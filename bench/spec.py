"""The records every layer shares: a trial's specification and the results columns that vary between
identical runs. They live here, below the trial, so that checkpoints, overrides and results can name them
without importing the trial (imports point down only)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

# the only columns that differ between identical runs
TIMING_COLUMNS = ("wall_s", "eval_s", "pretrain_s", "finished_at")
VOLATILE_COLUMNS = TIMING_COLUMNS + ("attempts",)  # ... and between runs where Ray lost a worker


@dataclass(frozen=True)
class TrialSpec:
    suite: str
    task: str
    method: str
    seed: int
    budget: str
    overrides: tuple[tuple[str, str], ...] = ()  # raw --set items (k, method.k, policy.k), sorted
    threads: int = 1
    device: str = "cpu"  # cpu | cuda | cuda:N | auto (cuda when available); see resolve_device
    checkpoint_dir: str = ""  # where the trial checkpoints at every evaluation ("" = never)
    memory_mb: float | None = None  # resident-memory limit of the trial's process (bench.memory)
    log: tuple[str, ...] = ()  # live loggers (bench.curves.LOGGERS)
    log_dir: str = ""  # where they write, one run per trial
    export_dir: str = ""  # where the final (and the pretrained) policy is exported ("" = nowhere)

    @property
    def label(self) -> str:
        return f"{self.suite}/{self.task}/{self.method}/seed{self.seed}"


@dataclass
class TrialResult:
    """What `bench.trial.run_trial` returns, ok or failed (it never raises).

    records: one dict per evaluation (the results columns of bench.results.COLUMNS that vary by row, and
    "metrics"); meta: the trial's provenance (config, pretraining, versions; "attempts" when the scheduler
    retried it); curve: one row per training iteration (bench.curves); resumed_at: the env step of the
    checkpoint it resumed from (None for a fresh start); wall_s: seconds run, kept for a failed trial that
    has no evaluation record to carry it."""

    spec: TrialSpec
    status: str  # "ok" | "failed"
    records: list[dict[str, Any]] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)
    error: str = ""
    curve: list[dict[str, Any]] = field(default_factory=list)
    resumed_at: int | None = None
    wall_s: float = float("nan")

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def seconds(self) -> float:
        """Seconds the trial ran: its last evaluation's clock, or wall_s when it has none."""
        return self.records[-1]["wall_s"] if self.records else self.wall_s

    @property
    def first_error_line(self) -> str:
        return self.error.splitlines()[0] if self.error else ""

    @classmethod
    def failed(cls, spec: TrialSpec, error: str, meta: dict[str, Any] | None = None,
               wall_s: float = float("nan")) -> TrialResult:
        return cls(spec, "failed", meta=dict(meta or {}), error=error, wall_s=wall_s)


@dataclass
class SweepSummary:
    """What `bench.scheduler.run_sweep` returns. stopped_by: the signal that stopped it (None: it ran to
    the end); not_run: trials left unfinished by a stop or a failed write; write_error: that error's line."""

    total: int
    ran: int = 0
    failed: int = 0
    failed_trials: list[str] = field(default_factory=list)
    stopped_by: int | None = None
    not_run: int = 0
    write_error: str = ""
    scores: list[str] = field(default_factory=list)  # the closing table's lines (bench.scheduler.start_to_final)
