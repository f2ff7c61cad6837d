"""Wall-clock accounting by phase (env stepping, policy sampling, value/log-prob passes, updates),
for `bench perf`. A process-wide accumulator: cheap enough to stay on in every run."""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager

PHASES = ("env", "sample", "value", "update")
_totals: dict[str, float] = defaultdict(float)


@contextmanager
def phase(name: str):
    t0 = time.perf_counter()
    try:
        yield
    finally:
        _totals[name] += time.perf_counter() - t0


def snapshot() -> dict[str, float]:
    return dict(_totals)


def since(before: dict[str, float]) -> dict[str, float]:
    """Seconds per phase accumulated after `before` (a snapshot())."""
    return {k: _totals.get(k, 0.0) - before.get(k, 0.0) for k in set(_totals) | set(before)}
