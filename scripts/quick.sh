#!/usr/bin/env bash
# The main job: a quick benchmark with the embedded defaults (toy suite, Gaussian PPO vs DPPO, 3 seeds,
# `quick` budget, local Ray), results in results/, leaderboard in reports/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export RAY_AUTH_MODE=disabled
.venv/bin/bench run --suite toy --methods gaussian_ppo,dppo "$@"
.venv/bin/bench report
