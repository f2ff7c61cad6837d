#!/usr/bin/env bash
# Create .venv (if missing) and install diffrl-bench with its test extras. torch is pinned to the CPU
# build that lies on these machines' disk (pip finds it through its configured find-links); installing
# it first keeps any dependency from pulling a CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then python3 -m venv .venv; fi
.venv/bin/pip install -q --upgrade pip
.venv/bin/pip install -q torch==2.13.0
.venv/bin/pip install -q -e ".[test]"
