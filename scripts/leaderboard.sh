#!/usr/bin/env bash
# The committed leaderboard: every registered method x every registered real suite (gym, metaworld, robosuite
# and any plug-in suite) x each suite's default tasks
# x 5 seeds at the quick budget (configs/leaderboard-quick.toml), into results/leaderboard/, its report in
# reports/leaderboard/.
# Days of compute on a 2-core machine, so it goes seed by seed (every method and suite gets seed 0 before
# any gets seed 1) and is resumable: Ctrl-C stops it cleanly, rerunning continues where it stopped, and a
# method added later (a new file or plug-in) runs only its own trials. Extra arguments go to every
# `bench run` (e.g. --workers 8, --ray-address HOST:PORT). The report and docs/results/leaderboard-runs.md are
# regenerated after each suite that wrote rows.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export RAY_AUTH_MODE=disabled
CONFIG=configs/leaderboard-quick.toml  # methods, budget, seeds and results directory
read -r RESULTS SEEDS < <(.venv/bin/python -c "import tomllib; c = tomllib.load(open('$CONFIG', 'rb')); print(c['results'], c['seeds'])")
status=0
# every registered suite but the small ones for tests (preset family toy): the real simulators, plug-ins too
SUITES=$(.venv/bin/python -c "from bench.registry import SUITES; print(' '.join(n for n in SUITES.names() if SUITES.get(n).preset_family != 'toy'))")
for seeds in $(seq 1 "$SEEDS"); do
  for suite in $SUITES; do
    rc=0
    .venv/bin/bench run --config "$CONFIG" --suite "$suite" --seeds "$seeds" "$@" || rc=$?
    if [ "$rc" -ge 128 ]; then exit "$rc"; fi  # stopped by a signal: rerun to resume
    if [ "$rc" -eq 2 ]; then exit 2; fi        # bad input
    [ "$rc" -eq 0 ] || status=$rc              # failed trials are rows; the sweep goes on
    # regenerated only when this step wrote rows (a resume passes finished steps in seconds)
    if [ "$RESULTS/results.parquet" -nt reports/leaderboard/leaderboard.md ]; then
      .venv/bin/bench report --results "$RESULTS" --out reports/leaderboard >/dev/null
      .venv/bin/python scripts/leaderboard_tables.py "$RESULTS" --runs > docs/results/leaderboard-runs.md
    fi
  done
done
exit "$status"
