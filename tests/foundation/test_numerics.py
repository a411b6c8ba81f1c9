"""The CPU dispatch pin (framework/_numerics.py): seeded runs give the same bits on every
x86-64-v3 machine only if OpenBLAS and numpy run the same kernels everywhere."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from framework import _numerics
from framework._numerics import PINNED, cpu_flags, dispatch, pin_cpu_dispatch

V3 = frozenset({"sse4_2", "avx", "avx2", "fma", "bmi1", "bmi2", "f16c", "movbe"})


def test_pins_both_libraries_on_x86_64_v3_and_keeps_a_users_choice() -> None:
    env: dict[str, str] = {}
    assert pin_cpu_dispatch(env, machine="x86_64", flags=V3) == PINNED
    assert env == {"OPENBLAS_CORETYPE": "Haswell", "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR"}
    chosen = {"OPENBLAS_CORETYPE": "Zen"}
    assert pin_cpu_dispatch(chosen, machine="x86_64", flags=V3) == {"NPY_DISABLE_CPU_FEATURES": PINNED[
        "NPY_DISABLE_CPU_FEATURES"]}
    assert chosen["OPENBLAS_CORETYPE"] == "Zen"


def test_pins_nothing_where_the_kernels_would_not_run() -> None:
    env: dict[str, str] = {}
    assert pin_cpu_dispatch(env, machine="aarch64", flags=V3) == {}
    assert pin_cpu_dispatch(env, machine="x86_64", flags=V3 - {"avx2"}) == {}
    assert pin_cpu_dispatch(env, machine="x86_64", flags=frozenset()) == {}
    assert env == {}


def test_reads_the_flags_line_of_cpuinfo(tmp_path: Path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2 fma bmi2\n\n"
                    "processor\t: 1\nflags\t\t: fpu\n")
    assert cpu_flags(info) == frozenset({"fpu", "avx2", "fma", "bmi2"})
    assert cpu_flags(tmp_path / "missing") == frozenset()


def _v3_machine() -> bool:
    return sys.platform == "linux" and os.uname().machine == "x86_64" and cpu_flags() >= _numerics._V3_FLAGS


def test_this_test_process_runs_the_pinned_kernels() -> None:
    """The venv's .pth pinned this process before numpy loaded: numpy's sin runs the AVX2
    (X86_V3) or baseline loop, never the AVX-512 one."""
    import numpy  # noqa: F401  (loaded already; dispatch() reads its loop)
    report = dispatch()
    if _v3_machine():
        assert {k: report[k] for k in PINNED} == PINNED
        assert report["numpy_sin_float64"] in ("X86_V3", "baseline(X86_V2)"), report
    else:
        assert "X86_V4" not in report.get("numpy_sin_float64", "")


def test_every_interpreter_of_the_venv_is_pinned_before_numpy() -> None:
    """``make install`` puts a .pth into the venv: a script that imports numpy first (the
    results scripts, the benches) still runs the pinned kernels."""
    env = {k: v for k, v in os.environ.items() if k not in PINNED}
    out = subprocess.run([sys.executable, "-c", "import numpy, os, sys; "
                          "print(os.environ.get('OPENBLAS_CORETYPE'), 'framework' in sys.modules)"],
                         env=env, capture_output=True, text=True, check=True, timeout=120, cwd="/")
    expected = "Haswell True" if _v3_machine() else "None True"
    assert out.stdout.split() == expected.split(), (out.stdout, out.stderr)
