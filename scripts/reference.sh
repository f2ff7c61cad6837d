#!/usr/bin/env bash
# Regenerates the committed reference sweeps (results/reference-*/) and their reports (reports/reference-*/).
# Each `bench run` resumes where a killed run stopped. Run from the repository root after scripts/setup.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
export RAY_AUTH_MODE=disabled
run() { local name=$1; shift; .venv/bin/bench run "$@" --results "results/$name"; .venv/bin/bench report --results "results/$name" --out "reports/$name"; }
run reference-toy-quick --suite toy --methods all --seeds 3
# the budget of the earlier hopper reference (40k env steps, evaluated every 8k), for a like-for-like comparison
run reference-gym-hopper-quick --suite gym --tasks hopper --methods dppo,gaussian_ppo,ncdpo --seeds 1 \
    --set budget.env_steps=40000 --set budget.eval_every=8000
run reference-metaworld-quick --suite metaworld --methods grpo,dppo            # the README's first command
run reference-metaworld-quick --suite metaworld --tasks pick-place-v3 --methods dlpo --seeds 1
# FPO's loss: the playground's eps-error on grid times (the default) against the plain velocity error with
# t ~ U[0, 1) (the harness's loss before the third fidelity review), on one shared flow checkpoint per seed
run reference-fpo-quick --suite metaworld --tasks pick-place-v3 --methods fpo --seeds 2
run reference-fpo-velocity-quick --suite metaworld --tasks pick-place-v3 --methods fpo --seeds 2 \
    --set fpo.cfm_target=velocity --set fpo.t_sampler=uniform
