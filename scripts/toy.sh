#!/usr/bin/env bash
# The second example: a quick toy benchmark, Gaussian PPO vs DPPO, 3 seeds, local Ray (about a minute
# a trial on two cores), results in results/toy/, leaderboard in reports/toy/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export RAY_AUTH_MODE=disabled
status=0
.venv/bin/bench run --suite toy --methods gaussian_ppo,dppo --results results/toy "$@" || status=$?
[ "$status" -eq 2 ] || .venv/bin/bench report --results results/toy --out reports/toy  # a report also when some trials failed
exit "$status"
