"""Wall-clock accounting by phase (env stepping, policy sampling, value/log-prob passes, updates),
for `bench perf`. A process-wide accumulator: cheap enough to stay on in every run."""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager

PHASES = ("env", "sample", "value", "update")
_totals: dict[str, float] = defaultdict(float)
_scope = [""]  # the open scope's prefix ("eval/" inside scope("eval"))


@contextmanager
def phase(name: str):
    t0, key = time.perf_counter(), _scope[0] + name
    try:
        yield
    finally:
        _totals[key] += time.perf_counter() - t0


@contextmanager
def scope(name: str):
    """A part of a trial apart from training (evaluation, checkpoints): its own total under `name`, and
    the phases inside it under "name/phase", so that "env" and the others stay training's alone."""
    t0, outer = time.perf_counter(), _scope[0]
    _scope[0] = f"{outer}{name}/"
    try:
        yield
    finally:
        _scope[0] = outer
        _totals[outer + name] += time.perf_counter() - t0


def snapshot() -> dict[str, float]:
    return dict(_totals)


def since(before: dict[str, float]) -> dict[str, float]:
    """Seconds per phase accumulated after `before` (a snapshot())."""
    return {k: _totals.get(k, 0.0) - before.get(k, 0.0) for k in set(_totals) | set(before)}
