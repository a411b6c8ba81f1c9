"""Compiled assembly of the ID-CLF-QP's small writes (numba, ``cache=True``, eager).

Why: outside the two BLAS products (``H = R^T R``, ``f = R^T r``) the per-tick assembly is
a dozen numpy calls on 3- to 20-element arrays, each costing 0.1-1.1 us of call overhead
for a few multiplies (docs/decisions/performance.md, "Kernels (second step)"). One
compiled call does the same element operations in the same order, so it gives the same
bits: every value is one IEEE multiply, subtract, add or negation of the same operands
(numba does not contract a * b + c into a fused multiply-add unless ``fastmath`` is set).
The BLAS products stay in numpy: their summation order is OpenBLAS's, not a loop's.

The signature is given, so the kernel is compiled (or loaded from ``plugins/__pycache__``)
when this module is imported, never on a tick; ``A`` layout arrays accept the
controller's views and C-contiguous buffers alike.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import float64, int32, njit, void

from framework.model import ANKLE_INDEX, NQ

_A2 = float64[:, :]
_A1 = float64[:]
_SENSE = int32[:]
_C1 = float64[::1]


@njit(void(_A1, _A2, _A1, _A1, _A1, _A2, _A2, _A1, _A1, _A1, _A1,
           float64, float64, float64, float64, float64, float64, float64, float64, float64, float64, float64),
      cache=True, nogil=True)
def assemble_small(jy: object, r: object, rv: object, x_prev: object, jdc: object,
                   jc: object, a_eq: object, b_eq: object, h_model: object, lb: object, ub: object,
                   c_out: float, rv0: float, s0: float, s1: float, s2: float, neg_sqrt_2sigma: float,
                   f0: float, f1: float, f2: float, u_ankle: float, u_max: float) -> None:
    """``IdClfQp._assemble`` before the products, for a model bound to the QP's rows with a
    constant J_f (every variant on the device model; any J_c: sole, pivot or pinned swing).

    - ``r[0, :NQ] = c_out * jy``, ``r[1:4, :NQ] = (s0, s1, s2)^T * jc`` (the weighted output
      and contact rows; numpy's multiply of the stacked rows by a column gives the same products);
    - ``rv[0:4] = (rv0, s0 jdc0, s1 jdc1, s2 jdc2)``, ``rv[4:4+n] = x_prev * -sqrt(2 sigma)``;
    - ``a_eq[:, NQ+1:NQ+4] = -jc.T``; ``b_eq = (f - h)[0:3], -h3, -h4`` plus the ankle torque;
    - the torque box ``lb[NQ], ub[NQ] = -u_max, u_max``.
    """
    for j in range(NQ):
        r[0, j] = c_out * jy[j]  # type: ignore[index]
        r[1, j] = s0 * jc[0, j]  # type: ignore[index]
        r[2, j] = s1 * jc[1, j]  # type: ignore[index]
        r[3, j] = s2 * jc[2, j]  # type: ignore[index]
    rv[0] = rv0  # type: ignore[index]
    rv[1] = s0 * jdc[0]  # type: ignore[index]
    rv[2] = s1 * jdc[1]  # type: ignore[index]
    rv[3] = s2 * jdc[2]  # type: ignore[index]
    for j in range(x_prev.shape[0]):  # type: ignore[attr-defined]
        rv[4 + j] = x_prev[j] * neg_sqrt_2sigma  # type: ignore[index]
    for i in range(NQ):
        for k in range(3):
            a_eq[i, NQ + 1 + k] = -jc[k, i]  # type: ignore[index]
    b_eq[0] = f0 - h_model[0]  # type: ignore[index]
    b_eq[1] = f1 - h_model[1]  # type: ignore[index]
    b_eq[2] = f2 - h_model[2]  # type: ignore[index]
    for i in range(3, NQ):
        b_eq[i] = -h_model[i]  # type: ignore[index]
    b_eq[ANKLE_INDEX] += u_ankle  # type: ignore[index]
    lb[NQ] = -u_max  # type: ignore[index]
    ub[NQ] = u_max  # type: ignore[index]


# --------------------------------------------------------------------------- the whole QP tick
# ``qp_tick``'s workspace: one float64 array the controller owns. The header holds the
# constants written at configure; J_y / J_h, x_prev, H, f, R and r are views the rest of
# the controller (and the numpy path) uses as its ordinary arrays.
K_AT_PIVOT, K_SENSED, K_PINNED, K_HEEL_X, K_TOE_X, K_FLAT = 0, 1, 2, 3, 4, 5
K_NEG_SQRT_2SIGMA, K_RATE, K_CLF_COST, K_W_CLF, K_SW_SENSED, K_SW_CONTACT = 6, 7, 8, 9, 10, 13
K_C_OUT, K_PIVOT_RX = 16, 17
_HEADER = 24
N_VAR = NQ + 1 + 3 + 1
WS_JYC = _HEADER                      # (4, NQ): row 0 J_y, rows 1-3 J_h (the model writes them)
WS_XPREV = WS_JYC + 4 * NQ            # (N_VAR,)
WS_H = WS_XPREV + N_VAR               # (N_VAR, N_VAR)
WS_F = WS_H + N_VAR * N_VAR           # (N_VAR,)
N_ROWS = 4 + N_VAR + 1                # R's rows: output, 3 contact, sqrt(2 sigma) I, sqrt(2 rho) delta
WS_R = WS_F + N_VAR                   # (N_ROWS, N_VAR), the constant rows written at configure
WS_RV = WS_R + N_ROWS * N_VAR         # (N_ROWS,)
WS_SIZE = WS_RV + N_ROWS
_INF = 1e30  # daqp's infinity (plugins/qp_backends.INF)


@njit(void(_C1, _A2, _A1, _A1, _SENSE, _A1, _A1, _A1, _A1,
           float64, float64, float64, float64, float64, float64, float64, float64, float64,
           float64, float64, float64, float64, float64),
      cache=True, nogil=True)
def qp_tick(ws: object, a: object, bu: object, bl: object, sense: object, h_model: object,
            jdh: object, q: object, qd: object, stance: float, by: float, nu: float, u_ankle: float,
            f0: float, f1: float, f2: float, g1: float, g2: float, u_lo: float, u_hi: float,
            v: float, lf: float, lg: float) -> None:
    """``IdClfQp`` from the model terms and J_y to the solver's input, in one call: the
    stance contact at the pivot (``_contact``), the lambda bounds and contact-row weights
    (``_forces``), the cost ``H = R^T R``, ``f = R^T r`` (``_assemble``), the dynamics rows,
    the torque box ``[u_lo, u_hi]`` (the caller's, per tick: the slew window), the CLF row
    or cost term, and what ``DaqpNative.solve_buffers`` adds before the C call (b_eq
    mirrored into the lower bounds, fixed variables as equalities).

    ``a``, ``bu``, ``bl``, ``sense`` are native daqp's arrays (bounds, then the NQ equality
    rows, then the CLF row). Every value is the numpy path's operation on the same operands:
    element products and sums as there (no FMA contraction without ``fastmath``), and the
    three sums of products (H, f, the pivot's pitch rate) through the same OpenBLAS calls,
    so the outputs are the numpy path's bits (docs/decisions/performance.md, "Controller,
    compiled").
    """
    n = N_VAR
    jyc = ws[WS_JYC:WS_JYC + 4 * NQ]  # type: ignore[index]
    sensed = ws[K_SENSED] != 0.0  # type: ignore[index]
    st = stance != 0.0
    # ---- the contact Jacobian J_c (3, NQ) and Jdot_c qd
    jc = np.empty((3, NQ))
    jdc = np.empty(3)
    rx = 0.0
    if not st and not sensed and ws[K_PINNED] != 0.0:  # type: ignore[index]
        for k in range(3):  # J_f = [I3 0] (the controller checked jf_constant), Jdot_f qd = 0
            for j in range(NQ):
                jc[k, j] = 1.0 if j == k else 0.0
            jdc[k] = 0.0
    else:
        for k in range(3):
            for j in range(NQ):
                jc[k, j] = jyc[(1 + k) * NQ + j]
            jdc[k] = jdh[k]  # type: ignore[index]
        if st and ws[K_AT_PIVOT] != 0.0:  # type: ignore[index]
            foot = q[2] + q[3] - q[4]  # type: ignore[index]
            px = 0.0
            flat = ws[K_FLAT]  # type: ignore[index]
            if foot < -flat:
                px = ws[K_HEEL_X]  # type: ignore[index]
            elif foot > flat:
                px = ws[K_TOE_X]  # type: ignore[index]
            if px != 0.0:
                rx, rz = px * np.cos(foot), -px * np.sin(foot)
                # J_h's pitch row . qd by BLAS ddot, as numpy's np.dot (contiguous operands:
                # numba's np.dot takes BLAS only for those)
                w = np.dot(jyc[3 * NQ:4 * NQ], np.ascontiguousarray(qd))
                for j in range(NQ):
                    jc[0, j] += rz * jc[2, j]
                    jc[1, j] -= rx * jc[2, j]
                d0, d1, d2 = jdc[0], jdc[1], jdc[2]
                jdc[0] = d0 + rz * d2 - w * w * rx
                jdc[1] = d1 - rx * d2 - w * w * rz
    ws[K_PIVOT_RX] = rx  # type: ignore[index]
    # ---- lambda bounds and the contact rows' weights
    if sensed:
        # lambda_x free in stance (held by the soft x contact row), measured Fz, My fixed
        if st:
            bl[NQ + 1], bu[NQ + 1] = -_INF, _INF  # type: ignore[index]
            s0, s1, s2 = ws[K_SW_SENSED], ws[K_SW_SENSED + 1], ws[K_SW_SENSED + 2]  # type: ignore[index]
        else:
            bl[NQ + 1], bu[NQ + 1] = 0.0, 0.0  # type: ignore[index]
            s0, s1, s2 = 0.0, 0.0, 0.0
        m = g2 + rx * g1  # the measured moment (about the sole point) about the pivot
        bl[NQ + 2] = bu[NQ + 2] = g1  # type: ignore[index]
        bl[NQ + 3] = bu[NQ + 3] = m  # type: ignore[index]
    else:
        free = st or ws[K_PINNED] != 0.0  # type: ignore[index]
        lo, hi = (-_INF, _INF) if free else (0.0, 0.0)
        for k in range(3):
            bl[NQ + 1 + k], bu[NQ + 1 + k] = lo, hi  # type: ignore[index]
        if free:
            s0, s1, s2 = ws[K_SW_CONTACT], ws[K_SW_CONTACT + 1], ws[K_SW_CONTACT + 2]  # type: ignore[index]
        else:
            s0, s1, s2 = 0.0, 0.0, 0.0
    # ---- the cost 1/2 |R x + r|^2: R's per-tick rows and r, then H = R^T R and f = R^T r
    # by np.dot, which numba sends to SciPy's OpenBLAS (dgemm / dgemv on the transposed view,
    # as numpy's own np.dot does): the same bits as the numpy path's products (tested)
    c = ws[K_C_OUT]  # type: ignore[index]
    r = ws[WS_R:WS_R + N_ROWS * n].reshape((N_ROWS, n))  # type: ignore[index]
    rv = ws[WS_RV:WS_RV + N_ROWS]  # type: ignore[index]
    for j in range(NQ):
        r[0, j] = c * jyc[j]
        r[1, j] = s0 * jc[0, j]
        r[2, j] = s1 * jc[1, j]
        r[3, j] = s2 * jc[2, j]
    rv[0] = c * (by - nu)
    rv[1] = s0 * jdc[0]
    rv[2] = s1 * jdc[1]
    rv[3] = s2 * jdc[2]
    neg = ws[K_NEG_SQRT_2SIGMA]  # type: ignore[index]
    for j in range(n):
        rv[4 + j] = ws[WS_XPREV + j] * neg  # type: ignore[index]
    rt = r.T
    hh = np.dot(rt, r)
    fv = np.dot(rt, rv)
    ff = ws[WS_F:WS_F + n]  # type: ignore[index]
    for i in range(n):
        ff[i] = fv[i]
        for j in range(n):
            ws[WS_H + i * n + j] = hh[i, j]  # type: ignore[index]
    # ---- dynamics rows: D qdd - B_knee u - J_c^T lambda = -H + B_ankle u_ankle + (F_f, 0, 0)
    for i in range(NQ):
        for k in range(3):
            a[i, NQ + 1 + k] = -jc[k, i]  # type: ignore[index]
    bu[n + 0] = f0 - h_model[0]  # type: ignore[index]
    bu[n + 1] = f1 - h_model[1]  # type: ignore[index]
    bu[n + 2] = f2 - h_model[2]  # type: ignore[index]
    for i in range(3, NQ):
        bu[n + i] = -h_model[i]  # type: ignore[index]
    bu[n + ANKLE_INDEX] += u_ankle  # type: ignore[index]
    for i in range(NQ):
        bl[n + i] = bu[n + i]  # type: ignore[index]
    # ---- the knee's torque box, per tick from the caller
    bl[NQ], bu[NQ] = u_lo, u_hi  # type: ignore[index]
    # ---- the CLF: inequality row (after the NQ equality rows) or a cost term on f
    if ws[K_CLF_COST] != 0.0:  # type: ignore[index]
        wl = ws[K_W_CLF] * lg  # type: ignore[index]
        for j in range(NQ):
            ff[j] += jyc[j] * wl
    else:
        for j in range(NQ):
            a[NQ, j] = jyc[j] * lg  # type: ignore[index]
        bu[n + NQ] = -ws[K_RATE] * v - lf - lg * by  # type: ignore[index]
    # ---- fixed variables are equalities (daqp sense 5)
    for i in range(n):
        sense[i] = 5 if bl[i] == bu[i] else 0  # type: ignore[index]


@njit(cache=True)
def _blas_products(r: Any, rv: Any, x: Any, y: Any) -> tuple[Any, Any, float]:
    rt = r.T
    return np.dot(rt, r), np.dot(rt, rv), np.dot(x, y)


def blas_agrees(seed: int = 0, trials: int = 20) -> bool:
    """True when numba's np.dot (SciPy's OpenBLAS) gives numpy's bits for the three products
    ``qp_tick`` takes from BLAS (R^T R, R^T r, a 5-vector dot) on random problems of the QP's
    sizes. Two OpenBLAS builds (numpy's and SciPy's wheels) could differ in kernels; the
    controller uses the kernel only where this holds (checked once, at import)."""
    rng = np.random.default_rng(seed)
    for _ in range(trials):
        r = rng.normal(size=(N_ROWS, N_VAR)) * rng.uniform(1e-3, 1e3, size=(N_ROWS, 1))
        rv = rng.normal(size=N_ROWS) * 1e2
        x, y = rng.normal(size=NQ), rng.normal(size=NQ)
        h, f, w = _blas_products(r, rv, x, y)
        if not (np.array_equal(h, np.dot(r.T, r)) and np.array_equal(f, np.dot(r.T, rv))
                and w == float(np.dot(x, y))):
            return False
    return True


#: numba's BLAS products equal numpy's here (see :func:`blas_agrees`)
BLAS_AGREES = blas_agrees()


# --------------------------------------------------------------------------- output + QP tick
# ``ctrl_tick``'s constants, after qp_tick's part of the workspace (written at configure):
# the PD gains, the scalar CLF, the phase, J_f's x row and the knee's two Bezier curves in
# Horner form (``framework.gait.Bezier``'s ``_c0``, ``_c1``, ``_c2``: highest power first).
O_KP, O_KD, O_P11, O_P12, O_P22, O_SPAN, O_NS_S, O_THIGH, O_PHASE_JAC = range(WS_SIZE, WS_SIZE + 9)
O_NCOEF = WS_SIZE + 9                 # 6 counts: (stance, non-stance) x (value, d1, d2)
O_JF0 = O_NCOEF + 6                   # (NQ,): J_f's x row (constant on the device model)
MAX_COEFFS = 16                       # per polynomial: degree <= 15 (the gait files have 6)
O_COEFFS = O_JF0 + NQ                 # 6 x MAX_COEFFS
O_OUT = O_COEFFS + 6 * MAX_COEFFS     # 8 results: y, ydot, y_d, yd_dot, b_y, V, LfV, LgV
O_FF = O_OUT + 8                      # (3,): F_f of this tick (the controller's ``last_ff``)
WS_SIZE_OUTPUT = O_FF + 3
KNEE = 3  # framework.model.KNEE_INDEX (checked by the controller)


@njit(cache=True, nogil=True, inline="always")
def _horner(ws: Any, k: int, t: float) -> float:
    """``Bezier._horner`` on the k-th stored polynomial: acc = acc * t + c, from acc = 0.0."""
    acc = 0.0
    base = O_COEFFS + k * MAX_COEFFS
    for i in range(int(ws[O_NCOEF + k])):
        acc = acc * t + ws[base + i]
    return acc


@njit(void(_C1, _A2, _A1, _A1, _SENSE, _A1, _A1, _A1, _A1,
           float64, float64, float64, float64, float64, float64, float64, float64),
      cache=True, nogil=True)
def ctrl_tick(ws: Any, a: Any, bu: Any, bl: Any, sense: Any, h_model: Any, jdh: Any, q: Any, qd: Any,
              stance: float, tau: float, ns_expected: float, u_ankle: float,
              g1: float, g2: float, u_lo: float, u_hi: float) -> None:
    """``IdClfQp._output`` (with the switch blend off), the PD term ``nu``, the scalar CLF's
    ``terms`` and then :func:`qp_tick`, in one call. F_f is read from ``ws[O_FF:O_FF + 3]`` (the
    controller's ``last_ff``, written before the call); ``ws[O_OUT:O_OUT + 8]`` receives
    (y, ydot, y_d, yd_dot, b_y, V, LfV, LgV); J_y is the workspace's row ``WS_JYC``. (17
    arguments: besides being fewer, CPython 3.11 counts a call with exactly 20 positional
    arguments as one more generation-0 allocation each time, which ran the collector every
    ~700 ticks.)

    The same operations on the same operands as the Python: Horner in plain floats, the
    phase's pitch terms by libm's cos and sin, ``grad . qd`` by BLAS ddot as numpy's
    ``np.dot`` of two 5-vectors, products and sums in the Python's order (no FMA contraction
    without ``fastmath``), so the same bits (tests/plugins/test_id_clf_qp_kernel.py)."""
    jyc = ws[WS_JYC:WS_JYC + 4 * NQ]
    st = stance != 0.0
    seg = 0 if st else 3
    yd = _horner(ws, seg, tau)
    dyd = _horner(ws, seg + 1, tau)
    ddyd = _horner(ws, seg + 2, tau)
    drift = 0.0
    if st and 0.0 < tau < 1.0:
        span = ws[O_SPAN]
        grad = np.empty(NQ)  # span * d tau / d q = J_f,x - J_h,x (+ the hip's lever on the pitch)
        for j in range(NQ):
            grad[j] = ws[O_JF0 + j] - jyc[NQ + j]
        thigh = ws[O_THIGH]
        pitch = q[2]
        if thigh == 0.0:  # StancePhase.pitch_terms
            dx_dpitch, pitch_drift = 0.0, 0.0
        else:
            rate = qd[2]
            dx_dpitch, pitch_drift = thigh * np.cos(pitch), -thigh * np.sin(pitch) * rate * rate
        grad[2] += dx_dpitch
        taud = np.dot(grad, np.ascontiguousarray(qd)) / span
        drift = (pitch_drift - jdh[0]) / span
        if ws[O_PHASE_JAC] != 0.0:  # J_y = e_knee - dy_d/dtau * dtau/dq
            s = -dyd / span
            for j in range(NQ):
                jyc[j] = grad[j] * s
            jyc[KNEE] += 1.0
        else:
            for j in range(NQ):
                jyc[j] = 0.0
            jyc[KNEE] = 1.0
    else:
        taud = 0.0
        if not st and tau < 1.0:
            taud = 1.0 / (ns_expected if ns_expected > 0.0 else ws[O_NS_S])
        for j in range(NQ):
            jyc[j] = 0.0
        jyc[KNEE] = 1.0
    by = -ddyd * taud * taud
    if ws[O_PHASE_JAC] != 0.0:
        by -= dyd * drift
    yd_dot = dyd * taud
    y, ydot = q[KNEE] - yd, qd[KNEE] - yd_dot
    nu = -ws[O_KP] * y - ws[O_KD] * ydot
    p11, p12, p22 = ws[O_P11], ws[O_P12], ws[O_P22]  # ScalarClf.terms
    v = p11 * y * y + 2.0 * p12 * y * ydot + p22 * ydot * ydot
    lf = 2.0 * p11 * y * ydot + 2.0 * p12 * ydot * ydot
    lg = 2.0 * (p12 * y + p22 * ydot)
    qp_tick(ws, a, bu, bl, sense, h_model, jdh, q, qd, stance, by, nu, u_ankle,
            ws[O_FF], ws[O_FF + 1], ws[O_FF + 2], g1, g2, u_lo, u_hi, v, lf, lg)
    ws[O_OUT], ws[O_OUT + 1], ws[O_OUT + 2], ws[O_OUT + 3] = y, ydot, yd, yd_dot
    ws[O_OUT + 4], ws[O_OUT + 5], ws[O_OUT + 6], ws[O_OUT + 7] = by, v, lf, lg


@njit(float64(_C1, _C1, float64, float64, float64, float64, float64, float64), cache=True, nogil=True)
def post_tick(ws: Any, x: Any, clamp: float, low: float, high: float, by: float, lf: float, lg: float) -> float:
    """``IdClfQp._result`` after a solve, for ``ctrl_tick``'s path: the knee torque clamped
    into the window (``clamp`` != 0: the solver's tolerance on the bound removed), x copied to
    x_prev, and the CLF's achieved ``Vdot = LfV + LgV (J_y qdd + b_y)``, returned (J_y . qdd by
    BLAS ddot, as numpy's ``np.dot`` of two 5-vectors)."""
    if clamp != 0.0:
        u = x[NQ]
        x[NQ] = low if u < low else high if u > high else u
    for i in range(N_VAR):
        ws[WS_XPREV + i] = x[i]
    ydd = np.dot(ws[WS_JYC:WS_JYC + NQ], x[0:NQ]) + by  # the regulated output's acceleration
    return lf + lg * ydd
