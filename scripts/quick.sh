#!/usr/bin/env bash
# The first command of the README, with its defaults: `bench run --suite metaworld --methods grpo,dppo`
# (Meta-World's default tasks, quick budget, 3 seeds, local Ray), results in results/, leaderboard in reports/.
# Extra arguments go to `bench run` (e.g. --dry-run). The toy sweep is scripts/toy.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export RAY_AUTH_MODE=disabled
status=0
.venv/bin/bench run --suite metaworld --methods grpo,dppo "$@" || status=$?
[ "$status" -eq 2 ] || .venv/bin/bench report  # a report also when some trials failed
exit "$status"
