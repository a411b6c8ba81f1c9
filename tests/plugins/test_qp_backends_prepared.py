"""``DaqpNative.solve_prepared`` (the controller's per-tick solve, its wrapper written out in
the fourth step: docs/decisions/performance.md) against daqp's own Python wrapper on the
same problems: the same solution bits, iterations and status, a solution the caller may
keep, other H / f arrays taken up, and the failures named."""

from __future__ import annotations

import daqp
import numpy as np
import pytest

from framework.signals import QpStatus
from plugins.qp_backends import INF, DaqpNative

N, N_EQ, N_IN = 6, 2, 1


def _native() -> DaqpNative:
    backend = DaqpNative(N, N_EQ, N_IN, warm_start=False)
    if backend.c_solver is None:
        pytest.skip("daqp's C entry point is not usable with this daqp")
    return backend


def _write(backend: DaqpNative, rng: np.random.Generator, box: float) -> tuple[np.ndarray, np.ndarray]:
    m = rng.normal(size=(N, N))
    h = m @ m.T + 0.1 * np.eye(N)
    f = rng.normal(size=N)
    backend.A[:] = rng.normal(size=backend.A.shape)
    eq = rng.normal(size=N_EQ)
    backend.bu[N:N + N_EQ] = backend.bl[N:N + N_EQ] = eq
    backend.bu[:N], backend.bl[:N] = box, -box
    backend.bu[N + N_EQ:], backend.bl[N + N_EQ:] = rng.uniform(0.0, 2.0, N_IN), -INF
    return h, f


def test_solve_prepared_is_daqps_own_solve_bit_for_bit() -> None:
    backend = _native()
    rng = np.random.default_rng(5)
    statuses = set()
    kept = []
    for i in range(300):
        box = (0.05, 0.5, 5.0, INF)[i % 4]
        h, f = _write(backend, rng, box)
        want_x, _, want_flag, info = daqp.solve(h, f, backend.A, backend.bu, backend.bl, backend.sense,
                                                eq_reduction=1)
        got = backend.solve_prepared(h, f)
        assert got.iterations == info["iterations"]
        assert got.solve_time_s >= 0.0
        if want_flag in (1, 2):
            assert got.status is QpStatus.SOLVED and got.x is not None
            assert got.x.tobytes() == np.asarray(want_x).tobytes()
            assert got.x is not backend.c_solver.x  # type: ignore[union-attr]
            kept.append((got.x, got.x.copy()))
        else:
            assert got.x is None
            assert got.status is {-1: QpStatus.INFEASIBLE, -4: QpStatus.MAX_ITER}.get(want_flag, QpStatus.FAILED)
        statuses.add(got.status)
    assert statuses == {QpStatus.SOLVED, QpStatus.INFEASIBLE}  # the small boxes cannot hold the rows
    assert all(x.tobytes() == first.tobytes() for x, first in kept)  # later solves left them alone
    assert len(kept) >= 100


def test_solve_prepared_takes_other_arrays() -> None:
    """A new H / f pair is pointed at (copied when not C-contiguous float64) before the call."""
    backend = _native()
    rng = np.random.default_rng(6)
    h, f = _write(backend, rng, INF)
    ref = backend.solve_prepared(h, f)
    assert ref.x is not None
    # same values in a strided view of a wider array: read through its pointer as C-contiguous
    # it would be another matrix (a Fortran copy of a symmetric H would not show that)
    wide = np.zeros((h.shape[0], 2 * h.shape[1]))
    wide[:, ::2] = h
    strided = wide[:, ::2]
    assert not strided.flags.c_contiguous
    again = backend.solve_prepared(strided, f.copy())
    assert again.x is not None and again.x.tobytes() == ref.x.tobytes()
    h2, f2 = h.copy(), -f
    other = backend.solve_prepared(h2, f2)
    want_x, *_ = daqp.solve(h2, f2, backend.A, backend.bu, backend.bl, backend.sense, eq_reduction=1)
    assert other.x is not None and other.x.tobytes() == np.asarray(want_x).tobytes()
    assert not np.array_equal(other.x, ref.x)
    with pytest.raises(ValueError, match=r"QP of 6 variables needs H \(6, 6\)"):
        backend.solve_prepared(np.eye(5), np.zeros(5))


def test_solve_prepared_needs_the_c_entry_point() -> None:
    backend = _native()
    backend._c = None
    with pytest.raises(RuntimeError, match="solve_prepared needs daqp's C entry point"):
        backend.solve_prepared(np.eye(N), np.zeros(N))
