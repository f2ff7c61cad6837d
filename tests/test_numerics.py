"""The kernels' code paths are pinned before torch loads, and every trial records what its numbers
depend on: the machine, those paths and the pretrained weights' SHA-256."""

import json
import os
import subprocess
import sys

import pytest
import torch

from bench import numerics
from bench.pretrain import weights_sha256

PROBE = ("import os, json, bench, torch; print(json.dumps({**{k: os.environ.get(k) for k in bench.numerics.PINNED}, "
         "'capability': torch.backends.cpu.get_cpu_capability()}))")


def _probe(**env) -> dict:
    base = {k: v for k, v in os.environ.items() if k not in numerics.PINNED and k != numerics.NATIVE}
    out = subprocess.run([sys.executable, "-c", PROBE], env={**base, **env}, capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout)


@pytest.mark.skipif(not numerics._has_avx2(), reason="the pinned paths need an x86-64 CPU with AVX2")
def test_import_bench_pins_the_kernels_before_torch_loads():
    got = _probe()
    assert {k: got[k] for k in numerics.PINNED} == numerics.PINNED
    assert got["capability"] == "AVX2"  # torch read the pin: ATen's dispatch follows it


def test_a_users_own_setting_and_the_opt_out_are_kept():
    assert _probe(MKL_CBWR="COMPATIBLE")["MKL_CBWR"] == "COMPATIBLE"
    got = _probe(**{numerics.NATIVE: "1"})
    assert all(got[k] is None for k in numerics.PINNED)


@pytest.mark.skipif(not numerics._has_avx2(), reason="the pinned paths need an x86-64 CPU with AVX2")
def test_torch_loaded_first_leaves_this_process_and_its_workers_unpinned_alike():
    """A process that loaded torch before bench cannot pin its own kernels: it tells its workers (which
    inherit its environment) not to pin theirs either, so serial and Ray runs agree."""
    child = "import bench, os; print(os.environ.get(\\'MKL_CBWR\\'))"
    probe = ("import os, sys, subprocess, torch, bench; "
             f"child = subprocess.run([sys.executable, '-c', '{child}'], capture_output=True, text=True).stdout; "
             "print(os.environ.get('MKL_CBWR'), os.environ.get('DIFFRL_BENCH_NATIVE_KERNELS'), child.strip())")
    base = {k: v for k, v in os.environ.items() if k not in numerics.PINNED and k != numerics.NATIVE}
    out = subprocess.run([sys.executable, "-c", probe], env=base, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["None", "1", "None"] and "imported before bench" in out.stderr


def test_the_tests_run_with_the_pinned_kernels():
    """conftest imports bench before torch: in-process (serial) trials run as Ray workers and `bench run` do."""
    if numerics._has_avx2():
        assert {k: os.environ.get(k) for k in numerics.PINNED} == numerics.PINNED
        assert torch.backends.cpu.get_cpu_capability() == "AVX2"


def test_fingerprint_names_the_machine_and_the_paths():
    fp = numerics.fingerprint()
    assert set(numerics.PINNED) <= set(fp) and fp["torch_build"] == torch.__version__
    assert fp["torch_cpu_capability"] == str(torch.backends.cpu.get_cpu_capability())


def test_weights_sha256_tells_weights_apart_bit_for_bit():
    torch.manual_seed(0)
    a = torch.nn.Linear(4, 3)
    b = torch.nn.Linear(4, 3)
    b.load_state_dict(a.state_dict())
    assert weights_sha256(a) == weights_sha256(b)
    with torch.no_grad():
        b.weight[0, 0] = torch.nextafter(b.weight[0, 0], torch.tensor(1.0))  # one bit of one weight
    assert weights_sha256(a) != weights_sha256(b)


@pytest.mark.parametrize(("flags", "env", "native"), [
    ("fpu avx2", {}, False),  # no bf16 units
    ("fpu avx2 avx512_bf16", {"ONEDNN_MAX_CPU_ISA": "AVX2"}, False),  # units, but the kernels held to AVX2
    ("fpu avx2 avx512_bf16", {"ATEN_CPU_CAPABILITY": "avx2"}, False),
    ("fpu avx2 amx_bf16", {}, True),
    ("fpu avx2 avx512_bf16", {}, True),
])
def test_bf16_pays_only_on_bf16_units_the_kernels_may_use(flags, env, native, monkeypatch):
    for k in ("ONEDNN_MAX_CPU_ISA", "ATEN_CPU_CAPABILITY"):
        monkeypatch.delenv(k, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setattr(numerics, "_cpuinfo", lambda field: flags if field == "flags" else "Some CPU")
    ok, why = numerics.bf16_native()
    assert ok == native and (ok or why)
    if env:
        assert numerics.NATIVE in why  # says how to let torch use the units


def test_bf16_on_a_cpu_where_it_is_slow_is_one_line_and_nothing_written(monkeypatch, capfd, tmp_path):
    from bench.cli import main

    monkeypatch.setattr(numerics, "bf16_native", lambda: (False, "this CPU has no bf16 matrix units"))
    rc = main(["run", "--suite", "toy", "--methods", "dppo", "--budget", "smoke", "--seeds", "1",
               "--set", "policy.precision=bf16", "--dry-run", "--results", str(tmp_path / "res")])
    err = capfd.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "policy.precision=bf16" in err[0] and "no bf16 matrix units" in err[0]
    assert not (tmp_path / "res").exists()
