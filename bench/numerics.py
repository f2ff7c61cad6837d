"""The CPU code paths torch's kernels take, pinned where that makes other machines give the same bits,
and a record of them for every trial.

torch picks its kernels by the CPU it finds: ATen's vectorized ops by instruction set (AVX-512 or AVX2),
oneDNN's convolutions by instruction set, MKL's matrix products by processor. Each choice changes
results in the last bits, and behaviour cloning and fine-tuning amplify them (a checkpoint rebuilt on
another machine scored 2 points apart). `pin()`, run when `bench` is imported, before torch loads:
- ATen and oneDNN run their AVX2 kernels, which every x86-64 CPU since 2013 has, whatever the vendor;
- MKL runs its reproducible AVX2 branch (MKL_CBWR=AVX2): the same results on every Intel CPU with AVX2.
  On other vendors' CPUs MKL takes its automatic reproducible branch instead (its documentation says
  so), so an AMD and an Intel machine can still differ in the last bits of a matrix product;
  MKL_CBWR=COMPATIBLE would make them agree but ran behaviour cloning 2-3x slower here.
Measured on this project's AMD EPYC (AVX-512) machine (docs/reference/reliability.md): the ATen pin
left the results checked bit-identical, the MKL one changed some matrix products in their last bits
(and with them four methods' toy scores), the oneDNN one changes the U-Net's convolutions. Every trial
records `fingerprint()` and its start's weights SHA-256, so runs that differ can be told apart.
Set DIFFRL_BENCH_NATIVE_KERNELS=1 to let torch choose; a variable already set in the environment is
kept."""

from __future__ import annotations

import os
import platform
import sys
from functools import cache

PINNED = {"ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "AVX2", "ONEDNN_MAX_CPU_ISA": "AVX2"}
NATIVE = "DIFFRL_BENCH_NATIVE_KERNELS"


@cache
def _cpuinfo(field: str) -> str:
    """The first `field` line's value in /proc/cpuinfo ('' where there is none)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(field):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def cpu_model() -> str:
    """The CPU's model name ('' where the platform does not say)."""
    return _cpuinfo("model name") or platform.processor()


def _has_avx2() -> bool:
    return "avx2" in _cpuinfo("flags").split()


def bf16_native() -> tuple[bool, str]:
    """Whether bf16 matrix products can run on this CPU's bf16 units: it has AMX-BF16 or AVX-512 BF16, and
    oneDNN and ATen may use them (`pin` holds them to AVX2, where bf16 is emulated, about 10x slower than
    fp32). -> (True, "") or (False, why not)."""
    flags = set(_cpuinfo("flags").split())
    units = sorted(flags & {"amx_bf16", "avx512_bf16"})
    if not units:
        cpu = cpu_model() or platform.machine()
        return False, f"this CPU ({cpu}) has no bf16 matrix units (AMX-BF16, AVX-512 BF16)"
    held = [k for k in ("ONEDNN_MAX_CPU_ISA", "ATEN_CPU_CAPABILITY") if os.environ.get(k, "").lower() == "avx2"]
    if held:
        return False, (f"its {' and '.join(units)} units are unused while {' and '.join(held)} hold the kernels "
                       f"to AVX2 (set {NATIVE}=1 to let torch choose)")
    return True, ""


def pin() -> None:
    """Pin the kernels' code paths (see the module docstring); a no-op off x86-64, without AVX2 or with
    DIFFRL_BENCH_NATIVE_KERNELS=1. Once torch is loaded its choices are made: then this process and the
    workers it starts (Ray's inherit its environment) all run unpinned, so that they agree, and a line
    says so."""
    if os.environ.get(NATIVE) == "1" or platform.machine() not in ("x86_64", "AMD64") or not _has_avx2():
        return
    if "torch" in sys.modules:
        if not any(k in os.environ for k in PINNED):
            os.environ[NATIVE] = "1"
            print("bench: torch was imported before bench, so its kernels run as torch chose them here and in "
                  "the workers this process starts; results can differ in their last bits from `bench run`'s "
                  "(import bench first to pin them)", file=sys.stderr)
        return
    for k, v in PINNED.items():
        os.environ.setdefault(k, v)


def machine_line(threads: int) -> str:
    """One line naming what a measurement ran on: the CPU, its cores, the torch threads per job, its vector
    and matrix units and whether the kernels are held to AVX2, the torch build (opens every `bench perf`)."""
    import torch

    flags = set(_cpuinfo("flags").split())
    units = [name for flag, name in (("avx2", "AVX2"), ("avx512f", "AVX-512"), ("avx512_bf16", "AVX-512 BF16"),
                                      ("amx_bf16", "AMX-BF16")) if flag in flags]
    held = os.environ.get("ATEN_CPU_CAPABILITY", "").lower() == "avx2" and os.environ.get(NATIVE) != "1"
    kernels = "held to AVX2" if held else f"torch's choice ({torch.backends.cpu.get_cpu_capability()})"
    return (f"machine: {cpu_model() or platform.machine()}, {os.cpu_count()} cores, {threads} torch thread(s) per "
            f"job, {' / '.join(units) or 'no AVX2'}, kernels {kernels}, torch {torch.__version__}")


def fingerprint() -> dict[str, str]:
    """What a trial's numbers depend on beyond its config: the machine, the kernels' code paths and
    the torch build. -> {"cpu", "machine", "torch_cpu_capability", "MKL_CBWR", ...}."""
    import torch

    out = {"cpu": cpu_model(), "machine": platform.machine(),
           "torch_cpu_capability": str(torch.backends.cpu.get_cpu_capability()),
           "torch_build": torch.__version__}
    out.update({k: os.environ.get(k, "") for k in PINNED})
    return out
