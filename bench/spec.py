"""The records every layer shares: a trial's specification and the results columns that vary between
identical runs. They live here, below the trial, so that checkpoints, overrides and results can name them
without importing the trial (imports point down only)."""

from __future__ import annotations

from dataclasses import dataclass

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
