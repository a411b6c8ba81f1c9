"""Same seeds, same bits on every x86-64 machine this project runs on.

OpenBLAS (numpy's and scipy's) chooses its kernels by CPU at load time, and numpy its SIMD
loops (``np.sin``, ``np.arcsin``, ``np.exp``, ... have AVX-512 loops that round otherwise
than the AVX2 ones). So one seeded trial gives other last bits on another CPU, and a chaotic
walk (the biped human, the knee-ankle QP's contact domains) another outcome: session 23 found
the digests and fall times pinned on an AVX-512 machine not reproducible on an AMD EPYC (AVX2)
under any OpenBLAS core type (docs/decisions/testing.md, "Numerics pinned to x86-64-v3").

Both are pinned to the AVX2 level (x86-64-v3) that every machine here has: OpenBLAS's Haswell
kernels and numpy without its AVX-512 loops. The libraries read these variables when they load,
so :func:`pin_cpu_dispatch` runs from ``framework/__init__.py`` (the CLI imports ``framework``
before numpy), and ``make install`` adds a ``.pth`` file to the venv that imports this module at
every interpreter's start (scripts that import numpy first, pytest, subprocesses).
A value already in the environment wins (a user may choose other kernels, and loses the
pinned bits). On a CPU without AVX2 and FMA, or not x86-64, nothing is pinned: Haswell kernels
would not run there, and such a machine has other bits anyway.
"""

from __future__ import annotations

import logging
import os
import platform
import sys
from collections.abc import MutableMapping
from pathlib import Path

#: the variables and the x86-64-v3 values (numpy >= 2.4 names its AVX-512 dispatch groups so)
PINNED: dict[str, str] = {
    "OPENBLAS_CORETYPE": "Haswell",
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",
}
#: the x86-64-v3 flags the Haswell kernels and numpy's X86_V3 loops execute
_V3_FLAGS = frozenset({"avx", "avx2", "fma", "bmi1", "bmi2", "f16c", "movbe"})

_log = logging.getLogger(__name__)


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The first CPU's feature flags (empty where /proc/cpuinfo is not readable)."""
    try:
        text = cpuinfo.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "flags":
            return frozenset(value.split())
    return frozenset()


def pin_cpu_dispatch(environ: MutableMapping[str, str] | None = None, machine: str | None = None,
                     flags: frozenset[str] | None = None) -> dict[str, str]:
    """Put :data:`PINNED` into ``environ`` (default ``os.environ``) where not set already;
    returns what this call set. Nothing on a machine that is not x86-64-v3."""
    env = os.environ if environ is None else environ
    arch = (machine if machine is not None else platform.machine()).lower()
    if arch not in ("x86_64", "amd64"):
        return {}
    if not (cpu_flags() if flags is None else flags) >= _V3_FLAGS:
        return {}
    applied: dict[str, str] = {}
    for key, value in PINNED.items():
        if key not in env:
            env[key] = value
            applied[key] = value
    if applied and environ is None and "numpy" in sys.modules:
        # the variables reach subprocesses, not this process's already loaded libraries
        _log.warning("numpy was imported before framework: its CPU dispatch is not pinned in this "
                     "process (import framework first for reproducible bits)")
    return applied


def dispatch() -> dict[str, str]:
    """What this process runs with: the pinned variables as set, and numpy's loop for sin."""
    report = {key: os.environ.get(key, "") for key in PINNED}
    if "numpy" in sys.modules:
        from numpy.lib.introspect import opt_func_info
        info = opt_func_info(func_name="sin", signature="float64.*").get("sin", {})
        report["numpy_sin_float64"] = str(next(iter(info.values()), {}).get("current", ""))
    return report

