"""Does bf16 pay on this CPU? A denoiser-sized MLP (4 x 512 Mish layers) forward and backward at batch 1,024,
fp32 vs bf16 autocast, one torch thread, best of three means of 20 passes, under the kernels `import bench`
chooses (pinned to AVX2 by default; DIFFRL_BENCH_NATIVE_KERNELS=1 lets torch choose).

    .venv/bin/python scripts/bf16_probe.py; DIFFRL_BENCH_NATIVE_KERNELS=1 .venv/bin/python scripts/bf16_probe.py
"""

from __future__ import annotations

import os
import time

import torch

import bench  # noqa: F401  (sets the kernel pins before torch loads)
from bench.numerics import NATIVE, bf16_native, cpu_model


def seconds_per_pass(net: torch.nn.Module, x: torch.Tensor, bf16: bool, passes: int = 20) -> float:
    t0 = time.perf_counter()
    for _ in range(passes):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = net(x).float().pow(2).mean()
        loss.backward()
    return (time.perf_counter() - t0) / passes


def main() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    dims = [128, 512, 512, 512, 16]
    layers: list[torch.nn.Module] = []
    for a, b in zip(dims, dims[1:]):
        layers += [torch.nn.Linear(a, b), torch.nn.Mish()]
    net, x = torch.nn.Sequential(*layers[:-1]), torch.randn(1024, 128)
    seconds_per_pass(net, x, False, 2), seconds_per_pass(net, x, True, 2)  # warm-up
    fp32 = min(seconds_per_pass(net, x, False) for _ in range(3))
    bf16 = min(seconds_per_pass(net, x, True) for _ in range(3))
    native, why = bf16_native()
    verdict = "yes" if native else f"no ({why})"
    print(f"{cpu_model()}, {NATIVE}={os.environ.get(NATIVE, '0')}: fp32 {fp32 * 1e3:.1f} ms, bf16 {bf16 * 1e3:.1f} ms "
          f"per pass (bf16 / fp32 = {bf16 / fp32:.2f}); bench allows bf16 here: {verdict}")


if __name__ == "__main__":
    main()
