"""The CPU code paths torch's kernels take, pinned so that the same command gives the same bits on
other x86 machines, and a record of them for every trial.

torch picks its kernels by the CPU it finds: ATen's vectorized ops by instruction set (AVX-512 or
AVX2), MKL's matrix products by processor (MKL runs other code on Intel than on AMD), oneDNN's
convolutions by instruction set. Each choice changes results in the last bits, and behaviour cloning
and fine-tuning amplify them: a checkpoint rebuilt on another machine scored 2 points apart. `pin()`
fixes all three to their AVX2 paths, which every x86-64 CPU since 2013 has, before torch loads. On
this project's AMD EPYC (AVX-512) machine the pinned paths give the same bits as the unpinned ones
for every kernel the policies use (docs/reference/reliability.md), so pinning changed no result.
Set DIFFRL_BENCH_NATIVE_KERNELS=1 to let torch choose (faster on some CPUs; results then depend on the
machine). A variable already set in the environment is kept."""

from __future__ import annotations

import os
import platform
import sys
from functools import cache

PINNED = {"ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "AVX2", "ONEDNN_MAX_CPU_ISA": "AVX2"}
NATIVE = "DIFFRL_BENCH_NATIVE_KERNELS"


@cache
def cpu_model() -> str:
    """The CPU's model name ('' where the platform does not say)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _has_avx2() -> bool:
    try:
        with open("/proc/cpuinfo") as fh:
            return any(line.startswith("flags") and " avx2" in line for line in fh)
    except OSError:
        return False


def pin() -> None:
    """Pin the kernels' code paths (see the module docstring); a no-op off x86-64, without AVX2, with
    DIFFRL_BENCH_NATIVE_KERNELS=1, or once torch is loaded (its choices are made by then)."""
    if os.environ.get(NATIVE) == "1" or "torch" in sys.modules or platform.machine() not in ("x86_64", "AMD64"):
        return
    if _has_avx2():
        for k, v in PINNED.items():
            os.environ.setdefault(k, v)


def fingerprint() -> dict[str, str]:
    """What a trial's numbers depend on beyond its config: the machine, the kernels' code paths and
    the torch build. -> {"cpu", "machine", "torch_cpu_capability", "MKL_CBWR", ...}."""
    import torch

    out = {"cpu": cpu_model(), "machine": platform.machine(),
           "torch_cpu_capability": str(torch.backends.cpu.get_cpu_capability()),
           "torch_build": torch.__version__}
    out.update({k: os.environ.get(k, "") for k in PINNED})
    return out
