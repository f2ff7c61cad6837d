"""Shared test setup: a private demo/checkpoint cache per test session, Ray without auth."""

from __future__ import annotations

import os

import pytest

os.environ["RAY_AUTH_MODE"] = "disabled"


@pytest.fixture(scope="session", autouse=True)
def bench_cache(tmp_path_factory):
    """Every test session starts from an empty cache, so pretraining and demo generation run too.
    Set before any test runs, so Ray workers started by a test inherit it."""
    path = tmp_path_factory.mktemp("diffrl-bench-cache")
    old = os.environ.get("DIFFRL_BENCH_CACHE")
    os.environ["DIFFRL_BENCH_CACHE"] = str(path)
    os.environ["RAY_AUTH_MODE"] = "disabled"
    yield path
    if old is None:
        os.environ.pop("DIFFRL_BENCH_CACHE", None)
    else:
        os.environ["DIFFRL_BENCH_CACHE"] = old
