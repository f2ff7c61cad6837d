#!/usr/bin/env bash
# The prepared CUDA check (for a machine with a GPU; CI has none): every method's smoke trial on the
# toy suite with its networks on the GPU, the device each trial recorded, and DPPO throughput
# at the reference Hopper config on cuda (fp32 and bf16). Run from the repository root after scripts/setup.sh.
set -euo pipefail
export RAY_AUTH_MODE=disabled DIFFRL_BENCH_CACHE="${DIFFRL_BENCH_CACHE:-$(mktemp -d)}"
out="${1:-$(mktemp -d)}"
.venv/bin/python -c "import torch; assert torch.cuda.is_available(), 'no CUDA GPU visible to torch'; print(torch.cuda.get_device_name(0))"
.venv/bin/bench run --suite toy --tasks reach --methods all --budget smoke --seeds 1 --scheduler serial \
    --device cuda --results "$out/gpu-smoke"
.venv/bin/python - "$out/gpu-smoke" <<'PY'
import json, sys
import pandas as pd
df = pd.read_parquet(f"{sys.argv[1]}/results.parquet")
for (m, st, meta) in df.groupby("trial_id").tail(1)[["method", "status", "meta"]].itertuples(index=False):
    print(f"{m:14s} {st:6s} device={json.loads(meta).get('device')}")
assert (df.status == "ok").all(), df[df.status != "ok"].error.iloc[0]
PY
.venv/bin/python -c "from bench.perf_peers import dppo_reference_iteration; dppo_reference_iteration(device='cuda')"
