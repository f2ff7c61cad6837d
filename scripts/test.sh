#!/usr/bin/env bash
# The test command: install, then run the whole test suite (toy suite, real simulators, Ray).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export RAY_AUTH_MODE=disabled
export DIFFRL_BENCH_CACHE="${DIFFRL_BENCH_CACHE:-$PWD/.cache-tests}"
.venv/bin/python -m pytest tests "$@"
