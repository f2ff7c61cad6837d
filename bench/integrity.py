"""End-to-end checksums for every file the harness writes and later trusts.

Conventions:
- Tables (results.parquet, curves.parquet) carry the SHA-256 of their content (`frame_sha256`: column names,
  dtypes and every value) in the parquet file's own metadata (pandas' `attrs`), so data and checksum land in
  one atomic rename. Each write keeps the file it replaces as `<name>.prev` (one previous generation).
- Tensor files (checkpoints, pretrained cache entries, exports) carry `CHECKSUM_KEY`: the SHA-256 of the rest of
  their content (`content_sha256`: keys, tensors by dtype, shape and bytes, plain values as JSON), inside the
  file.
- A file written before checksums existed has none: it is read as before and `bench verify` lists it as
  unchecked. A checksum that does not match is a `ChecksumError`.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import pandas as pd

CHECKSUM_KEY = "content_sha256"
PREVIOUS = ".prev"


class ChecksumError(ValueError):
    """A file's content differs from the checksum written with it."""


def frame_sha256(df: pd.DataFrame) -> str:
    """SHA-256 of a table's column names, dtypes and values (pandas' value hashes, row order kept)."""
    h = hashlib.sha256()
    h.update(json.dumps([[str(c), str(df[c].dtype)] for c in df.columns]).encode())
    h.update(str(len(df)).encode())
    for c in df.columns:
        h.update(pd.util.hash_pandas_object(df[c], index=False).to_numpy().tobytes())
    return h.hexdigest()


def write_table(path: Path, df: pd.DataFrame) -> None:
    """Atomically replace `path` by `df` with its checksum; the replaced file is kept as `<path>.prev`."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    prev_tmp = path.with_name(f".{path.name}{PREVIOUS}.{os.getpid()}.tmp")
    df = df.copy(deep=False)
    df.attrs = {"sha256": frame_sha256(df)}
    try:
        df.to_parquet(tmp, index=False)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        read_table(tmp)  # the checksum survives the round trip (else the write fails, the old file stays)
        if path.exists():
            prev_tmp.unlink(missing_ok=True)
            os.link(path, prev_tmp)
            os.replace(prev_tmp, path.with_name(path.name + PREVIOUS))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
        prev_tmp.unlink(missing_ok=True)


def read_table(path: Path) -> pd.DataFrame:
    """The table at `path`, its checksum verified (ChecksumError); a table without one is read as is."""
    df = pd.read_parquet(path)
    recorded = df.attrs.get("sha256") if isinstance(df.attrs, dict) else None
    df.attrs = {}
    if recorded is not None and frame_sha256(df) != recorded:
        raise ChecksumError(f"{Path(path).name}: its content differs from the checksum written with it")
    return df


def has_checksum(path: Path) -> bool:
    """Whether a table file records a checksum (False for one written before checksums, or unreadable)."""
    try:
        import pyarrow.parquet as pq

        attrs = (pq.read_schema(path).metadata or {}).get(b"PANDAS_ATTRS")
        return attrs is not None and "sha256" in json.loads(attrs)
    except Exception:
        return False


def content_sha256(blob: Any) -> str:
    """SHA-256 of a blob's content: keys in sorted order, tensors by dtype, shape and bytes, other values as
    JSON. torch.save's bytes are no fingerprint: they carry a random serialization id."""
    import torch

    h = hashlib.sha256()

    def feed(v):
        if isinstance(v, dict):
            h.update(b"{")
            for k in sorted(v, key=str):
                h.update(json.dumps(str(k)).encode())
                feed(v[k])
            h.update(b"}")
        elif isinstance(v, list | tuple):
            h.update(b"[")
            for x in v:
                feed(x)
            h.update(b"]")
        elif isinstance(v, torch.Tensor):
            t = v.detach().cpu().contiguous()
            h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        else:
            h.update(json.dumps(v, sort_keys=True, default=str).encode())

    feed(blob)
    return h.hexdigest()


def save_tensors(path: Path, blob: dict) -> None:
    """torch.save `blob` with its content checksum, atomically (a temporary file, fsync, rename)."""
    import torch

    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.save({**blob, CHECKSUM_KEY: content_sha256(blob)}, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load_tensors(path: Path, require: bool = False) -> dict:
    """A file `save_tensors` wrote (tensors and plain data only: never unpickles objects), its checksum verified
    (ChecksumError; also when it has none and `require`). Unreadable files raise what torch raises."""
    import torch

    blob = torch.load(path, weights_only=True, map_location="cpu")
    if not isinstance(blob, dict):
        raise ChecksumError(f"{Path(path).name}: not a checksummed tensor file")
    return verified(blob, Path(path).name, require)


def verified(blob: dict, name: str, require: bool = False) -> dict:
    """`blob` without its checksum entry, after checking it (ChecksumError on a mismatch, or when absent and
    `require`)."""
    blob = dict(blob)
    recorded = blob.pop(CHECKSUM_KEY, None)
    if recorded is None:
        if require:
            raise ChecksumError(f"{name}: no checksum recorded")
        return blob
    if content_sha256(blob) != recorded:
        raise ChecksumError(f"{name}: its content differs from the checksum written with it")
    return blob
