"""Per-iteration training curves: one row per (trial, iteration) with env steps, wall seconds,
optimizer steps, training NFE and every scalar the method's `train_iteration` returned. The driver
writes them to <results>/curves.parquet with the results (atomically, resumed and deduplicated the
same way); `bench run --log tensorboard|wandb|csv` streams the same rows live from each trial, one run
per trial named by its trial id, under <results>/logs/."""

from __future__ import annotations

import contextlib
import csv
import importlib.util
import json
import os
from pathlib import Path
from typing import Any

import pandas as pd

from bench.errors import UserError
from bench.names import safe_name
from bench.results import merge_trials, read_checked, write_atomic

CURVES_FILE = "curves.parquet"
LOGGERS = ("tensorboard", "wandb", "csv")
_PACKAGES = {"tensorboard": ("tensorboard", "tensorboard"), "wandb": ("wandb", "diffrl-bench[wandb]")}
CURVE_COLUMNS = ["trial_id", "suite", "task", "method", "seed", "budget", "config_hash", "iteration", "env_steps",
                 "wall_s", "grad_steps", "nfe", "episodes_seen"]


def parse_loggers(items: list[str]) -> tuple[str, ...]:
    """--log values (repeatable, comma-separated) -> sorted logger names; unknown or uninstalled: UserError."""
    names = sorted({n.strip() for item in items for n in item.split(",") if n.strip()})
    for n in names:
        if n not in LOGGERS:
            raise UserError(f"unknown --log {n!r}; accepted: {', '.join(LOGGERS)}")
        if n in _PACKAGES and importlib.util.find_spec(_PACKAGES[n][0]) is None:
            raise UserError(f"--log {n} needs the {_PACKAGES[n][0]!r} package; pip install {_PACKAGES[n][1]}")
    return tuple(names)


def curve_row(iteration: int, counters, wall_s: float, nfe: int, metrics: dict[str, float]) -> dict[str, Any]:
    """One iteration's row: the fixed columns first, then the method's metrics under their own names."""
    return {"iteration": iteration, "env_steps": counters.env_steps, "wall_s": wall_s,
            "grad_steps": counters.grad_steps, "nfe": nfe, "episodes_seen": counters.episodes,
            **{k: float(v) for k, v in sorted(metrics.items())}}


def curves_frame(key: dict[str, Any], trial_id: str, rows: list[dict[str, Any]]) -> pd.DataFrame:
    frame = pd.DataFrame([{"trial_id": trial_id, **key, **r} for r in rows])
    return frame.reindex(columns=CURVE_COLUMNS + sorted(set(frame.columns) - set(CURVE_COLUMNS)))


def load_curves(results_dir: Path) -> pd.DataFrame:
    path = Path(results_dir) / CURVES_FILE
    if not path.exists():
        return pd.DataFrame(columns=CURVE_COLUMNS)
    return read_checked(path)


def merge_curves(table: pd.DataFrame, new: pd.DataFrame) -> pd.DataFrame:
    """Replace any earlier rows of the new trials; canonical order (trial, iteration)."""
    return merge_trials(table, new, "iteration")


def write_curves(results_dir: Path, table: pd.DataFrame) -> None:
    """Atomic, like the results table."""
    write_atomic(Path(results_dir) / CURVES_FILE, table)


def run_name(trial_id: str) -> str:
    """A trial id as one directory name."""
    return safe_name(trial_id)


class TrialLog:
    """The live loggers of one trial. `done` are the rows already logged by an earlier process of a
    resumed trial (from its checkpoint): the CSV is rewritten from them and TensorBoard purges later
    steps, so an iteration rerun after a resume is never logged twice."""

    def __init__(self, kinds: tuple[str, ...], log_dir: Path, name: str, config: dict[str, Any],
                 done: list[dict[str, Any]]):
        self.dir, self.rows = Path(log_dir) / name, list(done)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.csv = self.dir / "curve.csv" if "csv" in kinds else None
        if self.csv:
            self._rewrite_csv()
        self.tb = self.wandb = None
        if "tensorboard" in kinds:
            from torch.utils.tensorboard import SummaryWriter
            from torch.utils.tensorboard.summary import hparams

            purge = done[-1]["env_steps"] + 1 if done else None
            self.tb = SummaryWriter(str(self.dir), purge_step=purge)
            flat = {k: (v if isinstance(v, int | float | str | bool) else json.dumps(v)) for k, v in config.items()}
            for summary in hparams(flat, {}):
                self.tb.file_writer.add_summary(summary)
            self.tb.add_text("config", json.dumps(config, indent=1, sort_keys=True, default=str))
        if "wandb" in kinds:
            import wandb

            self.wandb = wandb.init(project=os.environ.get("WANDB_PROJECT", "diffrl-bench"), name=name, id=name,
                                    dir=str(self.dir), config=config, resume="allow",
                                    mode=os.environ.get("WANDB_MODE", "offline"))

    def _rewrite_csv(self) -> None:
        fields = list(dict.fromkeys(k for r in self.rows for k in r)) or ["iteration"]
        tmp = self.csv.with_suffix(".tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields)
            w.writeheader()
            w.writerows(self.rows)
        os.replace(tmp, self.csv)
        self._fields = fields

    def log(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        if self.csv:
            if set(row) - set(self._fields):
                self._rewrite_csv()
            else:
                with open(self.csv, "a", newline="") as f:
                    csv.DictWriter(f, fieldnames=self._fields).writerow(row)
        step = int(row["env_steps"])
        scalars = {("train/" if k not in CURVE_COLUMNS else "progress/") + k: v
                   for k, v in row.items() if k not in ("env_steps",)}
        if self.tb:
            for k, v in scalars.items():
                self.tb.add_scalar(k, v, global_step=step)
        if self.wandb:
            self.wandb.log(scalars, step=step)

    def log_eval(self, record: dict[str, Any]) -> None:
        step = int(record["env_steps"])
        scalars = {f"eval/{k}": record[k] for k in ("normalized_score", "return_mean", "success_rate")}
        if self.tb:
            for k, v in scalars.items():
                self.tb.add_scalar(k, v, global_step=step)
        if self.wandb:
            self.wandb.log(scalars, step=step)

    def close(self) -> None:
        if self.tb:
            self.tb.close()
        if self.wandb:
            self.wandb.finish()


@contextlib.contextmanager
def trial_log(kinds: tuple[str, ...], log_dir: str, name: str, config: dict[str, Any], done: list[dict[str, Any]]):
    """A TrialLog, or a no-op when no logger is asked for."""
    log = TrialLog(kinds, Path(log_dir), name, config, done) if kinds and log_dir else None
    try:
        yield log
    finally:
        if log:
            log.close()
