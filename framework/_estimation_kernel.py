"""Compiled insole scan for :class:`framework.estimation.InsoleProcessor` (numba, eager,
``cache=True``): the per-scan clip, cell sum, three weighted sums and running averages of
``InsoleProcessor.ingest`` in one call instead of a dozen numpy calls on 101 cells.

Same bits as the numpy code, operation for operation: the clip is ``np.maximum(cells, 0.0)``'s
result (NaN kept, everything not above +0.0 becomes +0.0); the cell sum is numpy's pairwise
summation (8 accumulators below 128 elements, numpy's ``pairwise_sum``); the three weighted
sums are ``np.dot`` inside numba, which calls SciPy's OpenBLAS ``dgemv`` (numpy's calls its
own OpenBLAS build); the exact re-summation every 1000 scans is the column sums of
``parts.sum(axis=0)`` (rows added in order). :func:`agrees` checks all of it against numpy
at import on random scans with zeros of both signs and NaNs; the estimator uses the kernel
only where it agrees (docs/decisions/performance.md, "Controller, compiled").
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import float64, njit, void

# the scan state (one float64 array; integers are exact in float64 far beyond these counts)
S_FZ, S_XF, S_YF, COUNT, HEAD, SINCE_EXACT = 0, 1, 2, 3, 4, 5
N_PER_KPA, WINDOW, EXACT_EVERY = 6, 7, 8
RAW_FZ, FZ, MY, COP_X, COP_Y = 9, 10, 11, 12, 13
STATE_SIZE = 14

_C1 = float64[::1]
_C2 = float64[:, ::1]


@njit(cache=True)
def _pairwise_sum(a: Any) -> float:
    """numpy's ``pairwise_sum`` for n <= 128 (the insole's 101 cells; larger n not used)."""
    n = a.shape[0]
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    r0, r1, r2, r3, r4, r5, r6, r7 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
    i = 8
    stop = n - n % 8
    while i < stop:
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i]
        i += 1
    return res


@njit(void(_C1, _C2, _C2, _C2, _C1), cache=True, nogil=True)
def scan(cells: Any, ring: Any, parts: Any, weights: Any, st: Any) -> None:
    """One new scan: clip into the ring's head row, raw load, the scan's (Fz, sum x F,
    sum y F) replacing the oldest's in the running sums, and the averaged outputs."""
    head = int(st[HEAD])
    row = ring[head]
    for i in range(cells.shape[0]):
        v = cells[i]
        row[i] = v if (v > 0.0 or v != v) else 0.0  # np.maximum(v, 0.0): NaN kept, -0.0 -> 0.0
    st[RAW_FZ] = _pairwise_sum(row) * st[N_PER_KPA]
    old = parts[head]
    ofz, oxf, oyf = old[0], old[1], old[2]
    new = np.dot(weights, row)
    fz, xf, yf = new[0], new[1], new[2]
    old[0], old[1], old[2] = fz, xf, yf
    window = int(st[WINDOW])
    st[HEAD] = (head + 1) % window
    st[SINCE_EXACT] += 1.0
    if st[SINCE_EXACT] >= st[EXACT_EVERY]:  # exact sums now and then: no rounding drift
        st[SINCE_EXACT] = 0.0
        for c in range(3):
            s = parts[0, c]
            for k in range(1, parts.shape[0]):
                s += parts[k, c]
            st[S_FZ + c] = s
    else:
        st[S_FZ] += fz - ofz
        st[S_XF] += xf - oxf
        st[S_YF] += yf - oyf
    if st[COUNT] < window:
        st[COUNT] += 1.0
    inv = 1.0 / st[COUNT]
    fz = st[S_FZ] * inv
    if fz > 1e-9:
        my = st[S_XF] * inv
        st[FZ], st[MY], st[COP_X], st[COP_Y] = fz, my, my / fz, st[S_YF] * inv / fz
    else:
        st[FZ] = st[MY] = st[COP_X] = st[COP_Y] = 0.0


def agrees(seed: int = 0, n_cells: int = 101, window: int = 5, scans: int = 30) -> bool:
    """True when :func:`scan` gives the numpy code's bits on random scans (negative cells,
    both zeros, a NaN) for every output, including one exact re-summation."""
    rng = np.random.default_rng(seed)
    weights = np.ascontiguousarray(rng.normal(size=(3, n_cells)) * rng.uniform(0.01, 10.0, size=(3, n_cells)))
    ring, parts = np.zeros((window, n_cells)), np.zeros((window, 3))
    st = np.zeros(STATE_SIZE)
    st[N_PER_KPA], st[WINDOW], st[EXACT_EVERY] = 0.37, window, 7
    ref_parts = np.zeros((window, 3))
    s = [0.0, 0.0, 0.0]
    count = head = since = 0
    for k in range(scans):
        cells = rng.normal(size=n_cells) * 80.0
        cells[rng.integers(n_cells)] = -0.0
        cells[rng.integers(n_cells)] = 0.0
        if k == scans - 1:
            cells[3] = np.nan
        scan(cells, ring, parts, weights, st)
        row = np.maximum(cells, 0.0)
        raw = float(row.sum()) * 0.37
        old = ref_parts[head].tolist()
        ref_parts[head] = np.dot(weights, row)
        new = ref_parts[head].tolist()
        head = (head + 1) % window
        since += 1
        if since >= 7:
            since = 0
            s = ref_parts.sum(axis=0).tolist()
        else:
            s = [s[i] + (new[i] - old[i]) for i in range(3)]
        count = min(count + 1, window)
        inv = 1.0 / count
        fz = s[0] * inv
        out = [fz, s[1] * inv, s[1] * inv / fz, s[2] * inv / fz] if fz > 1e-9 else [0.0] * 4
        want = np.array([raw, *out])
        got = st[RAW_FZ:COP_Y + 1]
        if not (want.tobytes() == got.tobytes() and ring[(head - 1) % window].tobytes() == row.tobytes()
                and parts.tobytes() == ref_parts.tobytes()):
            return False
    return True


#: the kernel gives numpy's bits here (checked once, at import)
AGREES = agrees()
