"""`bench verify`: check every file a results directory (and, with `--cache`, the cache) holds against the
checksum written with it, as `git fsck` does. Nothing is changed; the exit status says whether all is well.

Each file is "ok" (its checksum matches), "unchecked" (written before checksums: read as it is) or "CORRUPT"
(a mismatch, or unreadable), with the reason.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path

from bench.integrity import CHECKSUM_KEY, PREVIOUS, ChecksumError, has_checksum, read_table, verified

OK, UNCHECKED, CORRUPT = "ok", "unchecked", "CORRUPT"
Finding = tuple[str, str, str]  # (path, status, detail)


def _table(path: Path, schema: Callable | None = None) -> Finding:
    try:
        df = read_table(path)
        if schema is not None:
            schema(df, path)
    except Exception as exc:
        return str(path), CORRUPT, str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return str(path), (OK if has_checksum(path) else UNCHECKED), f"{len(df)} rows"


def _tensors(path: Path) -> Finding:
    import torch

    try:
        raw = torch.load(path, weights_only=True, map_location="cpu")  # read once, checked as load_tensors does
        if not isinstance(raw, dict):
            raise ChecksumError(f"{path.name}: not a checksummed tensor file")
        verified(raw, path.name)
    except Exception as exc:
        return str(path), CORRUPT, str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return str(path), (OK if CHECKSUM_KEY in raw else UNCHECKED), ""


def _export(path: Path) -> Finding:
    from bench.export import load_policy

    try:
        load_policy(path)
    except Exception as exc:
        return str(path), CORRUPT, str(exc).splitlines()[0]
    import torch

    raw = (json.loads((path / "config.json").read_text()) if path.is_dir()
           else torch.load(path, weights_only=True, map_location="cpu"))
    return str(path), (OK if CHECKSUM_KEY in raw else UNCHECKED), ""


def _demos(path: Path) -> Finding:
    from bench.data import load_episodes

    try:
        load_episodes(path)
    except Exception as exc:
        return str(path), CORRUPT, str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    meta = path.with_suffix(".json")
    recorded = meta.exists() and "sha256" in json.loads(meta.read_text())
    return str(path), (OK if recorded else UNCHECKED), ""


def results_findings(results_dir: Path) -> Iterator[Finding]:
    from bench.curves import CURVES_FILE
    from bench.results import RESULTS_FILE, check_schema

    d = Path(results_dir)
    for name, schema in ((RESULTS_FILE, check_schema), (CURVES_FILE, None)):
        for path in (d / name, d / (name + PREVIOUS)):
            if path.exists():
                yield _table(path, schema)
    for path in sorted((d / ".checkpoints").glob("*.pt")):
        yield _tensors(path)
    policies = d / "policies"
    for path in sorted(policies.glob("*.pt")) + sorted(p for p in policies.glob("*") if p.is_dir()):
        yield _export(path)


def cache_findings(cache: Path) -> Iterator[Finding]:
    for path in sorted((cache / "policies").rglob("*.pt")):
        yield _tensors(path)
    for path in sorted((cache / "demos").rglob("*.npz")):
        yield _demos(path)


def verify(results_dir: Path | None, cache: Path | None, log=print) -> int:
    """Print one line per file checked, then a summary -> 0 when nothing is corrupt, else 1."""
    found = []
    if results_dir is not None:
        found += list(results_findings(results_dir))
    if cache is not None:
        found += list(cache_findings(cache))
    for path, status, detail in found:
        log(f"{status:9s} {path}" + (f": {detail}" if detail else ""))
    counts = {s: sum(f[1] == s for f in found) for s in (OK, UNCHECKED, CORRUPT)}
    log(f"verified {len(found)} file(s): {counts[OK]} ok, {counts[UNCHECKED]} unchecked (written before "
        f"checksums), {counts[CORRUPT]} corrupt")
    return 1 if counts[CORRUPT] else 0
