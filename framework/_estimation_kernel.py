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

import math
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


# --------------------------------------------------------------------------- the estimator's tick
# ``Estimator``'s per-tick float work (``framework.estimation.Estimator.update`` after the
# frame's Python reads: the contact guard, the pre-swing guard, the domain switch, the stance
# base or the IMU's swing base, the socket wrench, the phase) on one state array. Every value
# is the Python's operation on the same operands (libm's sin, cos and atan2, no FMA
# contraction without ``fastmath``), so the same bits; ``tests/foundation/test_estimation_kernel.py``
# runs both over recorded and synthetic ticks.
# outputs (the EstimatedState's arrays, then the scalars read back per tick)
E_Q, E_QD, E_SOCKET, E_GROUND = 0, 5, 10, 13
E_STANCE, E_TAU, E_EXPECTED, E_SWITCHED = 16, 17, 18, 19
# state
E_ANCHOR_X, E_ANCHOR_Z, E_PIVOT_X, E_T_SWITCH, E_T_LIFT_OFF, E_T_PREV = 20, 21, 22, 23, 24, 25
E_HAS_LAST, E_LAST_STANCE, E_TRAILING, E_GUARD_T, E_SWITCHES = 26, 27, 28, 29, 30
# constants (written once)
C_LS, C_LSH, C_H, C_MX, C_MZ, C_MP, C_IMU_OFF = 32, 33, 34, 35, 36, 37, 38
C_PITCH_IMU, C_STANCE_IMU, C_HEEL, C_TOE, C_ADAPT, C_SCUFF, C_PRE_SWING = 39, 40, 41, 42, 43, 44, 45
C_HAS_GAIT, C_X0, C_SPAN, C_THIGH, C_STANCE_S, C_NS_S = 46, 47, 48, 49, 50, 51
C_ON, C_OFF, C_DWELL, C_DT, C_FLAT, C_RAW = 52, 53, 54, 55, 56, 57
# the insole processor's arrays in the same buffer: cells, window, and where each part starts
C_NCELLS, C_WINDOW, C_O_ST, C_O_W, C_O_RING, C_O_PARTS = 58, 59, 60, 61, 62, 63
EST_SIZE = 64
_X, _Z, _PITCH, _KNEE, _ANKLE = 0, 1, 2, 3, 4
_VX, _VZ, _RATE, _KD, _AD = 5, 6, 7, 8, 9


@njit(cache=True, nogil=True, inline="always")
def _pivot(es: Any, pitch: float) -> float:
    """``Estimator._pivot``."""
    foot = pitch + es[_KNEE] - es[_ANKLE]
    if foot < -es[C_FLAT]:
        return es[C_HEEL]
    return es[C_TOE] if foot > es[C_FLAT] else 0.0


@njit(cache=True, nogil=True, inline="always")
def _point_offset(es: Any, px: float, pitch: float, knee: float, ankle: float,
                  r0: float, r1: float, r2: float) -> tuple[float, float, float, float]:
    """``Estimator._point_offset`` (with ``_sole_offset``)."""
    ls, lsh, h = es[C_LS], es[C_LSH], es[C_H]
    a1, a2, a3 = pitch, pitch + knee, pitch + knee - ankle
    q1, q2, q3 = r0, r0 + r1, r0 + r1 - r2
    s1, c1, s2, c2, s3, c3 = math.sin(a1), math.cos(a1), math.sin(a2), math.cos(a2), math.sin(a3), math.cos(a3)
    x = -ls * s1 - lsh * s2 - h * s3
    z = -ls * c1 - lsh * c2 - h * c3
    vx = -ls * c1 * q1 - lsh * c2 * q2 - h * c3 * q3
    vz = ls * s1 * q1 + lsh * s2 * q2 + h * s3 * q3
    if px == 0.0:
        return x, z, vx, vz
    a3 = pitch + knee - ankle
    q3 = r0 + r1 - r2
    s3, c3 = math.sin(a3), math.cos(a3)
    return x + px * c3, z - px * s3, vx - px * s3 * q3, vz - px * c3 * q3


@njit(cache=True, nogil=True, inline="always")
def _trailing_toe(es: Any, fz: float, t: float) -> bool:
    """``Estimator._trailing_toe``."""
    expected = es[E_EXPECTED] if math.isfinite(es[E_EXPECTED]) else es[C_NS_S]
    window = es[C_PRE_SWING] * expected
    if es[E_TRAILING] != 0.0:
        if t - es[E_T_LIFT_OFF] >= window + es[C_SCUFF]:
            es[E_TRAILING] = 0.0
            return False
        es[E_TRAILING] = 1.0 if fz >= es[C_OFF] else 0.0
        return True
    if fz > es[C_ON] and t - es[E_T_LIFT_OFF] < window:
        es[E_TRAILING] = 1.0
        return True
    return False


@njit(cache=True, nogil=True, inline="always")
def _guard(es: Any, fz: float, t: float) -> bool:
    """``framework.gait.ContactGuard.update``."""
    if t - es[E_GUARD_T] < es[C_DWELL]:
        return False
    if es[E_STANCE] != 0.0 and fz < es[C_OFF]:
        es[E_STANCE] = 0.0
    elif es[E_STANCE] == 0.0 and fz > es[C_ON]:
        es[E_STANCE] = 1.0
    else:
        return False
    es[E_GUARD_T] = t
    es[E_SWITCHES] += 1.0
    return True


@njit(cache=True, nogil=True, inline="always")
def _on_switch(es: Any, t: float, was_stance: bool) -> None:
    """``Estimator._on_switch``."""
    if was_stance:
        has_held = math.isfinite(es[E_T_SWITCH])
        held = t - es[E_T_SWITCH] if has_held else 0.0
        if has_held and held < es[C_SCUFF] and math.isfinite(es[E_T_LIFT_OFF]):
            es[E_T_SWITCH] = es[E_T_LIFT_OFF]  # a scuff: the interrupted non-stance goes on
            return
        es[E_HAS_LAST] = 1.0 if has_held else 0.0
        es[E_LAST_STANCE] = held
        es[E_T_LIFT_OFF] = t
    else:
        px = _pivot(es, es[_PITCH]) if es[C_STANCE_IMU] != 0.0 else 0.0
        ox = _point_offset(es, px, es[_PITCH], es[_KNEE], es[_ANKLE], 0.0, 0.0, 0.0)[0]
        es[E_ANCHOR_X], es[E_ANCHOR_Z] = es[_X] + ox, 0.0
        es[E_PIVOT_X] = px
    es[E_T_SWITCH] = t


@njit(void(_C1, _C1, float64, float64, float64, float64, float64, float64,
           float64, float64, float64, float64, float64, float64, float64, float64, float64, float64,
           float64, float64, float64),
      cache=True, nogil=True)
def est_tick(es: Any, cells: Any, t: float,
             knee_ok: float, knee: float, kd: float, ankle_ok: float, ankle: float, ad: float,
             ins_ok: float, new_scan: float, imu_ok: float, qw: float, qx: float, qy: float, qz: float,
             gyro_y: float, lc_ok: float, lfx: float, lfz: float, lmy: float) -> None:
    """``Estimator.update`` from the frame's numbers (the Python reads the frame and checks its
    healths and the insole's sequence number): with ``new_scan`` the insole scan first
    (:func:`scan` on the processor's arrays, which follow the state in ``es``: one array
    argument for all); ``es[E_SWITCHED]`` says whether the guard switched."""
    n, win = int(es[C_NCELLS]), int(es[C_WINDOW])
    o_st, o_w, o_ring, o_parts = int(es[C_O_ST]), int(es[C_O_W]), int(es[C_O_RING]), int(es[C_O_PARTS])
    st = es[o_st:o_st + STATE_SIZE]
    if knee_ok != 0.0:
        es[_KNEE], es[_KD] = knee, kd
    if ankle_ok != 0.0:
        es[_ANKLE], es[_AD] = ankle, ad
    es[E_SWITCHED] = 0.0
    if ins_ok != 0.0:
        if new_scan != 0.0:
            scan(cells, es[o_ring:o_ring + win * n].reshape((win, n)), es[o_parts:o_parts + win * 3].reshape((win, 3)),
                 es[o_w:o_w + 3 * n].reshape((3, n)), st)
        fz_n = st[FZ]
        # raw: the latest scan's load, a scan ahead of the moving average (opt-in, walking.md)
        contact_fz = st[RAW_FZ] if es[C_RAW] != 0.0 else fz_n
        es[E_GROUND], es[E_GROUND + 1], es[E_GROUND + 2] = math.nan, fz_n, -st[MY]
        was_stance = es[E_STANCE] != 0.0
        free = was_stance or es[C_PRE_SWING] == 0.0 or not _trailing_toe(es, contact_fz, t)
        if free and _guard(es, contact_fz, t):
            es[E_SWITCHED] = 1.0
            _on_switch(es, t, was_stance)
    else:
        es[E_GROUND] = es[E_GROUND + 1] = es[E_GROUND + 2] = math.nan
    stance = es[E_STANCE] != 0.0
    imu = imu_ok != 0.0
    ip = ir = 0.0
    if imu:  # imu_pitch_rad, less the mount's pitch
        ip = math.atan2(2.0 * (qw * qy - qz * qx), 1.0 - 2.0 * (qx * qx + qy * qy)) - es[C_IMU_OFF]
        ir = gyro_y
    if stance:  # Estimator._stance_base
        knee, ankle, kd, ad = es[_KNEE], es[_ANKLE], es[_KD], es[_AD]
        use_imu = es[C_STANCE_IMU] != 0.0 and imu
        if use_imu:
            pitch, rate = ip, ir
        else:
            pitch, rate = ankle - knee, ad - kd
        px = _pivot(es, pitch) if use_imu else 0.0
        ox, oz, vx, vz = _point_offset(es, px, pitch, knee, ankle, rate, kd, ad)
        if px != es[E_PIVOT_X]:
            es[E_ANCHOR_X], es[E_ANCHOR_Z] = es[_X] + ox, es[_Z] + oz
            es[E_PIVOT_X] = px
        es[_X], es[_Z], es[_PITCH] = es[E_ANCHOR_X] - ox, es[E_ANCHOR_Z] - oz, pitch
        es[_VX], es[_VZ], es[_RATE] = -vx, -vz, rate
    elif imu:
        es[_PITCH], es[_RATE] = ip, ir
        dt = t - es[E_T_PREV] if math.isfinite(es[E_T_PREV]) else es[C_DT]
        es[_X] += es[_VX] * dt
        es[_Z] += es[_VZ] * dt
    es[E_T_PREV] = t
    if lc_ok != 0.0:  # _socket_wrench
        pitch = es[_PITCH]
        th = pitch + es[C_MP]
        c, s = math.cos(th), math.sin(th)
        fx = c * lfx + s * lfz
        fz = -s * lfx + c * lfz
        cb, sb = math.cos(pitch), math.sin(pitch)
        mx, mz = es[C_MX], es[C_MZ]
        rx = cb * mx + sb * mz
        rz = -sb * mx + cb * mz
        es[E_SOCKET], es[E_SOCKET + 1], es[E_SOCKET + 2] = fx, fz, lmy + rz * fx - rx * fz
    else:
        es[E_SOCKET] = es[E_SOCKET + 1] = es[E_SOCKET + 2] = math.nan
    # Estimator._phase
    if es[C_HAS_GAIT] == 0.0:
        es[E_TAU] = 0.0
        return
    expected = es[C_NS_S]
    if es[C_ADAPT] != 0.0 and es[E_HAS_LAST] != 0.0:
        expected *= es[E_LAST_STANCE] / es[C_STANCE_S]
    es[E_EXPECTED] = expected
    if stance:
        pitch = ip if es[C_PITCH_IMU] != 0.0 and imu else es[_PITCH]
        knee, ankle = es[_KNEE], es[_ANKLE]
        a2 = pitch + knee
        sole_x = -es[C_LS] * math.sin(pitch) - es[C_LSH] * math.sin(a2) - es[C_H] * math.sin(a2 - ankle)
        tau = (-sole_x + es[C_THIGH] * math.sin(pitch) - es[C_X0]) / es[C_SPAN]
    else:
        tau = (t - es[E_T_SWITCH]) / expected
    # min(1.0, max(0.0, tau)) as Python's builtins take it (the first argument unless the
    # second is strictly greater / smaller: a NaN gives 0.0)
    tau = tau if tau > 0.0 else 0.0
    es[E_TAU] = tau if tau < 1.0 else 1.0


@njit(cache=True)
def _trig(v: Any, out: Any) -> None:
    for i in range(v.shape[0]):
        out[i, 0], out[i, 1] = math.sin(v[i]), math.cos(v[i])
        out[i, 2] = math.atan2(v[i], v[(i + 1) % v.shape[0]])


def tick_agrees(seed: int = 0, n: int = 200) -> bool:
    """True when numba's sin, cos and atan2 give Python's ``math`` bits here (the estimator's
    tick takes its trigonometry from them; the whole tick is tested against the Python in
    tests/foundation/test_estimation_kernel.py)."""
    v = np.random.default_rng(seed).uniform(-4.0, 4.0, n)
    v[:4] = (0.0, -0.0, 1e-300, math.pi)
    out = np.empty((n, 3))
    _trig(v, out)
    want = [(math.sin(a), math.cos(a), math.atan2(a, v[(i + 1) % n])) for i, a in enumerate(v.tolist())]
    return bool(np.array(want).tobytes() == out.tobytes())


#: the estimator's tick takes libm's bits here (checked once, at import)
TICK_AGREES = tick_agrees()


def compiled_entry(dispatcher: Any) -> Any:
    """The compiled function behind a one-signature numba dispatcher, called without the
    dispatcher's per-call type resolution (~0.03 us an argument, ~0.6 us for ``est_tick``).
    Its unboxing checks no shape and only the item size of a dtype: a float32 or int32 array
    is refused, an int64 one is read as float64 bits, and a strided array passed where the
    signature says C layout is read as contiguous memory (measured: no error, wrong values;
    tests/plugins/test_id_clf_qp_kernel.py). So only arrays of known shape, dtype and layout
    may be passed (the callers' own buffers, inputs checked per call).
    Anything else than one compiled signature: the dispatcher itself."""
    sigs = getattr(dispatcher, "signatures", None)
    if not sigs or len(sigs) != 1:
        return dispatcher
    res = getattr(dispatcher, "overloads", {}).get(sigs[0])
    return getattr(res, "entry_point", None) or dispatcher
