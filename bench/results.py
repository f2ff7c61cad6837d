"""The results table: one Parquet file per results directory, one row per (trial, evaluation point),
plus one row per failed trial. Written atomically by the driver; a lock keeps two runs apart."""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path
from typing import Any

import pandas as pd

from bench import RESULTS_SCHEMA_VERSION
from bench.errors import UserError
from bench.integrity import PREVIOUS, ChecksumError, read_table, write_table
from bench.spec import VOLATILE_COLUMNS, TrialResult

RESULTS_FILE = "results.parquet"
KEY = ["suite", "task", "method", "seed", "budget", "config_hash"]
COLUMNS = KEY + [
    "trial_id", "status", "eval_index", "iteration", "env_steps", "wall_s", "nfe", "grad_steps", "episodes_seen",
    "return_mean", "return_std", "success_rate", "normalized_score", "eval_episodes", "eval_sampler",
    "eval_env_steps", "eval_s", "pretrain_s", "common_sampler", "common_score", "common_success_rate",
    "common_return_mean", "metrics",
    "error", "config", "meta", "resume_exact", "schema_version", "finished_at", "attempts", "variant",
]

# columns added within a schema version (timings): a table written before them reads with them empty
ADDED_COLUMNS = ("pretrain_s", "common_sampler", "common_score", "common_success_rate", "common_return_mean",
                 "variant")  # variant: the trial's --set items that apply to it ("" for none; bench.overrides)


def trial_id(key: dict[str, Any]) -> str:
    return "/".join(str(key[k]) for k in KEY)


def records_to_frame(result: TrialResult, chash: str, finished_at: str) -> pd.DataFrame:
    """A run_trial() result -> rows with the COLUMNS schema."""
    s = result.spec
    key = {"suite": s.suite, "task": s.task, "method": s.method, "seed": s.seed, "budget": s.budget,
           "config_hash": chash}
    meta = dict(result.meta)
    config = json.dumps(meta.pop("config", {}), sort_keys=True, default=str)
    attempts = int(meta.pop("attempts", 1))
    variant = str(meta.pop("variant", ""))
    resume_exact = bool(meta.get("resume_exact", True))
    base = {**key, "trial_id": trial_id(key), "status": result.status, "error": result.error,
            "config": config, "meta": json.dumps(meta, sort_keys=True, default=str),
            "resume_exact": resume_exact, "schema_version": RESULTS_SCHEMA_VERSION, "finished_at": finished_at,
            "attempts": attempts, "variant": variant}
    rows = [{**base, **{k: v for k, v in r.items() if k != "metrics"},
             "metrics": json.dumps(r["metrics"], sort_keys=True)} for r in result.records]
    if not rows:
        rows = [{**base, "eval_index": -1, "wall_s": result.wall_s, "metrics": "{}"}]
    return pd.DataFrame(rows).reindex(columns=COLUMNS)


def load(results_dir: Path) -> pd.DataFrame:
    """The table, or an empty one. A corrupt file or another schema version is a UserError."""
    path = Path(results_dir) / RESULTS_FILE
    if not path.exists():
        return pd.DataFrame(columns=COLUMNS)
    df = read_checked(path)
    try:
        versions = set(df["schema_version"].dropna().astype(int)) if "schema_version" in df else {None}
    except (TypeError, ValueError):
        versions = {"unreadable"}
    if versions - {RESULTS_SCHEMA_VERSION}:
        raise UserError(f"{path} has results schema version {sorted(versions, key=str)}; this bench reads version "
                        f"{RESULTS_SCHEMA_VERSION}: use a new --results directory")
    check_schema(df, path)  # after the version: another version's table has other columns
    return df.reindex(columns=COLUMNS) if set(ADDED_COLUMNS) - set(df.columns) else df


def load_many(dirs: list[Path]) -> pd.DataFrame:
    """Several results directories as one table. A trial found in more than one is kept once when its
    rows agree (timings aside); rows that disagree are a UserError naming the trial and both directories."""

    tables, seen = [], {}
    for d in dirs:
        df = load(d)
        for tid, rows in df.groupby("trial_id", sort=False):
            if tid not in seen:
                seen[tid] = (d, rows)
                continue
            other_dir, other = seen[tid]
            a, b = (x.drop(columns=list(VOLATILE_COLUMNS)).sort_values("eval_index").reset_index(drop=True)
                    for x in (other, rows))
            if not a.equals(b):
                raise UserError(f"trial {tid} is in {other_dir} and {d} with different rows; report those "
                                "directories separately or remove one of its copies")
            df = df[df["trial_id"] != tid]
        tables.append(df)
    tables = [t for t in tables if len(t)]
    return pd.concat(tables, ignore_index=True) if tables else pd.DataFrame(columns=COLUMNS)


def method_labels(df: pd.DataFrame) -> pd.Series:
    """Each row's method as the report names it: the method, and its variant's settings in brackets
    (`grpo[actor_lr=1e-05]`) where the trial was given any."""
    variant = df["variant"].fillna("").astype(str) if "variant" in df else pd.Series("", index=df.index)
    return df["method"].astype(str).where(variant == "", df["method"].astype(str) + "[" + variant + "]")


def completed_ids(df: pd.DataFrame) -> set[str]:
    return set(df.loc[df["status"] == "ok", "trial_id"])


def merge_trials(df: pd.DataFrame, new: pd.DataFrame, order: str) -> pd.DataFrame:
    """Replace any earlier rows of the new trials (e.g. a failed attempt); canonical order (trial_id, order)."""
    keep = df[~df["trial_id"].isin(set(new["trial_id"]))]
    parts = [p for p in (keep, new) if len(p)]
    out = pd.concat(parts, ignore_index=True) if parts else new
    return out.sort_values(["trial_id", order], kind="stable").reset_index(drop=True)


def merge(df: pd.DataFrame, new: pd.DataFrame) -> pd.DataFrame:
    return merge_trials(df, new, "eval_index")


def write(results_dir: Path, df: pd.DataFrame) -> None:
    write_atomic(Path(results_dir) / RESULTS_FILE, df)


def write_atomic(path: Path, df: pd.DataFrame) -> None:
    """Write a temporary file beside `path`, fsync, rename over it: a reader sees the old or the new table, with
    its checksum; the replaced one stays as `<path>.prev` (bench.integrity.write_table)."""
    write_table(path, df)


def read_checked(path: Path) -> pd.DataFrame:
    """A table read with its checksum verified. A corrupt or truncated one is a UserError naming the last good
    copy (`<path>.prev`, when it verifies) to restore."""
    try:
        return read_table(path)
    except Exception as exc:
        why = "its content differs from its checksum" if isinstance(exc, ChecksumError) else type(exc).__name__
        prev = path.with_name(path.name + PREVIOUS)
        try:
            read_table(prev)
            fix = f"the last good copy is {prev}: restore it with `cp {prev} {path}`"
        except Exception:
            fix = "no good previous copy is kept: restore it from a backup, or move it away to start fresh"
        raise UserError(f"{path} is corrupt ({why}); {fix}") from None


SCHEMA_CHECKS = {"trial_id": "string", "status": "string", "seed": "integer", "eval_index": "integer"}
SCORE_BOUND = 1e4  # |normalized score| beyond this is no score of any suite: a damaged or hand-edited table


def check_schema(df: pd.DataFrame, path: Path) -> None:
    """The columns every reader relies on, their kinds, and finite, bounded scores; a UserError otherwise."""
    missing = [c for c in KEY + ["trial_id", "status", "eval_index", "normalized_score"] if c not in df]
    if missing:
        raise UserError(f"{path} is not a results table: it lacks column(s) {', '.join(missing)}")
    extra = [c for c in df.columns if c not in COLUMNS]
    if extra:
        raise UserError(f"{path} has column(s) no results table of this bench has: {', '.join(map(str, extra))}; "
                        "the table is damaged or was written by another tool")
    for col, kind in SCHEMA_CHECKS.items():
        ok = (pd.api.types.is_integer_dtype(df[col]) if kind == "integer" else
              pd.api.types.infer_dtype(df[col], skipna=False) in ("string", "empty"))
        if not ok:
            raise UserError(f"{path}: column {col} must hold {kind}s; the table is damaged or was edited by hand")
    score = pd.to_numeric(df["normalized_score"], errors="coerce")
    ok_rows = df["status"] == "ok"
    bad = ok_rows & df["normalized_score"].notna() & ~(score.abs() <= SCORE_BOUND)
    if bad.any():
        row = df[bad].iloc[0]
        raise UserError(f"{path}: trial {row['trial_id']} has normalized score {row['normalized_score']!r} (finite "
                        f"and within ±{SCORE_BOUND:g} expected); the table is damaged or was edited by hand")
    if "success_rate" in df:
        sr = pd.to_numeric(df["success_rate"], errors="coerce")
        bad = df["success_rate"].notna() & ~((sr >= 0) & (sr <= 1))
        if bad.any():
            raise UserError(f"{path}: trial {df[bad].iloc[0]['trial_id']} has a success rate outside [0, 1]; "
                            "the table is damaged or was edited by hand")


class ResultsLock:
    """Exclusive advisory lock on a results directory for the lifetime of a `bench run`."""

    def __init__(self, results_dir: Path):
        self.path = Path(results_dir) / ".lock"
        self.fh = None

    def __enter__(self):
        self.fh = open(self.path, "w")
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.fh.close()
            raise UserError(f"another bench run is writing to {self.path.parent}; wait for it to finish or use "
                            "another --results directory") from None
        return self

    def __exit__(self, *exc):
        fcntl.flock(self.fh, fcntl.LOCK_UN)
        self.fh.close()


def check_writable(results_dir: Path) -> None:
    """Create the directory if needed and prove it is writable, without touching existing results."""
    results_dir = Path(results_dir)
    try:
        results_dir.mkdir(parents=True, exist_ok=True)
        probe = results_dir / f".probe.{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UserError(f"results directory {results_dir} is not writable ({exc.strerror}); "
                        "pass a writable --results DIR") from None
