"""Shared test setup: a private demo/checkpoint cache per test session, Ray without auth."""

from __future__ import annotations

import os

import pytest

import bench  # noqa: F401 - before anything loads torch: the tests run with the kernels `bench run` pins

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


# The inner loop: `pytest -m fast` (`bash scripts/test.sh -m fast`) runs these modules' tests that are not
# marked slow, under 2 minutes on 2 cores: the numerics of every method's pieces, configs, statistics and the
# docs. The whole suite (CI) runs everything.
FAST_MODULES = {"test_advantage", "test_stats", "test_config", "test_imports", "test_docs", "test_reference_defaults",
                "test_diffusion", "test_flow", "test_dlpo_ncdpo", "test_grpo_family", "test_leaderboard_tables",
                "test_numerics", "test_pretrain_recipe", "test_offpolicy"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module.__name__.rpartition(".")[2] in FAST_MODULES and not item.get_closest_marker("slow"):
            item.add_marker(pytest.mark.fast)
