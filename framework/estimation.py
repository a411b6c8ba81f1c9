"""State estimation of the prosthesis equivalent subsystem (paper section III-B).

Per tick: joints from the encoders; the floating base from the stance foot
(foot flat, inverse kinematics) in stance and from the IMU pitch and rate in
non-stance; the domain from the insole force with hysteresis; the phase tau;
the insole processed as in the paper (Gaussian spatial smoothing, then a moving
average in time) to Fz, My and CoP (the domain switches on that Fz, or with
``estimation.contact_signal: raw`` on the latest scan's plain cell sum; a load rising
in pre-swing, before the normative toe-off, is the trailing toe and starts no stance:
``estimation.pre_swing_guard``); and the socket wrench F_f in world axes from
the load cell through its mount and the base pitch. Conventions:
``docs/conventions.md``. Missing or unhealthy inputs give ``valid=False`` with a
reason; forces that cannot be measured are NaN.

Base x/z velocity in non-stance is held from lift-off: by Galilean invariance
neither H nor Jdot_h qd depends on it, so the controllers do not see it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from framework import _estimation_kernel as _scan_kernel
from framework.config.device import DeviceSpec
from framework.config.estimation import EstimationConfig
from framework.gait import ContactGuard, Gait, StancePhase, load_gait, resolve_gait_path
from framework.gaitfit import NORMATIVE_STANCE_FRACTION
from framework.insole import insole_layout
from framework.signals import (
    Domain,
    EstimatedState,
    FloatArray,
    Health,
    ImuSample,
    InsoleFrame,
    JointState,
    SensorFrame,
    Wrench,
)

NAN3 = np.full(3, math.nan)
#: Foot pitch within which a rigid sole counts as flat (IMU orientation noise is ~0.1 deg).
FLAT_FOOT_RAD = 0.02
_NAN3_LIST = [math.nan, math.nan, math.nan]
# enum members as module constants: attribute lookups on the enum class cost per tick
_OK = Health.OK
_NDARRAY, _F64, _F64_STRIDES = np.ndarray, np.dtype(np.float64), (8,)
_STANCE, _NON_STANCE = Domain.STANCE, Domain.NON_STANCE


@dataclass(frozen=True, slots=True)
class InsoleSummary:
    fz_n: float
    my_nm: float
    cop_x_m: float
    cop_y_m: float


_ZERO_SUMMARY = InsoleSummary(0.0, 0.0, 0.0, 0.0)
_RAW_FZ, _COP_Y1 = _scan_kernel.RAW_FZ, _scan_kernel.COP_Y + 1  # the compiled scan's outputs
#: Scans between exact recomputations of the running sums.
_EXACT_SUM_EVERY = 1000


def _round8(k: int) -> int:
    return (k + 7) // 8 * 8


class InsoleProcessor:
    """Gaussian smoothing over the cell grid, moving average over scans, summary.

    Smoothing, the moving average and the sums behind Fz, My and the CoP are all
    linear, so per scan only three dot products of the clipped cells with
    precomputed weight rows are needed (``1^T S``, ``x^T S``, ``y^T S`` scaled to
    newtons), and the moving average keeps running sums of those three numbers.
    The full smoothed map is built on demand (:meth:`smoothed_map_kpa`), for
    display only. Per scan the work is one compiled call (``framework/_estimation_kernel``,
    the same bits as the numpy code, which stays for ``compiled=False`` and wherever the
    kernel's import-time check against numpy fails).
    """

    def __init__(self, device: DeviceSpec, sigma_cells: float, window: int, compiled: bool = True,
                 head: int = 0) -> None:
        layout = insole_layout(device.foot.insole)
        self.x = layout.x_m
        self.y = layout.y_m
        self.area_m2 = layout.cell_area_m2
        if sigma_cells > 0.0:
            dx = (layout.x_m[:, None] - layout.x_m[None, :]) / layout.pitch_m
            dy = (layout.y_m[:, None] - layout.y_m[None, :]) / layout.pitch_m
            w = np.exp(-(dx * dx + dy * dy) / (2.0 * sigma_cells**2))
            w[w < 1e-6] = 0.0
            # normalised convolution: every output is a weighted mean over cells on the insole
            self.smooth = w / w.sum(axis=1, keepdims=True)
        else:
            self.smooth = np.eye(layout.n_cells)
        # rows: Fz, sum(x F), sum(y F) of the smoothed map per kPa of each raw cell
        rows = np.stack([np.ones(layout.n_cells), layout.x_m, layout.y_m])
        weights = np.ascontiguousarray(rows @ self.smooth) * (1000.0 * self.area_m2)
        self.window = window
        n = self.n_cells = layout.n_cells
        self._cells_shape = (n,)
        self._n_per_kpa = 1000.0 * self.area_m2
        # one buffer (the estimator's compiled tick gets it as one argument; ``head`` floats
        # in front are its own state): the scan state, the weights, the ring of clipped raw
        # scans (for the map) and the per-scan (Fz, sum x F, sum y F); each part starts on a
        # multiple of 8 floats
        sizes = (_scan_kernel.STATE_SIZE, 3 * n, window * n, window * 3)
        offsets, at = [], _round8(head)
        for size in sizes:
            offsets.append(at)
            at = _round8(at + size)
        self.buffer = np.zeros(at)
        self.offsets = (offsets[0], offsets[1], offsets[2], offsets[3])
        o_st, o_w, o_ring, o_parts = self.offsets
        self._st = self.buffer[o_st:o_st + sizes[0]]  # the compiled scan's sums and outputs
        self.weights = self.buffer[o_w:o_w + sizes[1]].reshape(3, n)
        self.weights[:] = weights
        self._cells = self.buffer[o_ring:o_ring + sizes[2]].reshape(window, n)
        self._parts = self.buffer[o_parts:o_parts + sizes[3]].reshape(window, 3)
        self.compiled = compiled and _scan_kernel.AGREES
        self._scan = _scan_kernel.scan
        self.reset()

    def reset(self) -> None:
        self._cells[:] = 0.0
        self._parts[:] = 0.0
        self._s_fz = self._s_xf = self._s_yf = 0.0
        self._count = self._head = self._since_exact = 0
        self._last_seq = -1
        st = self._st
        st[:] = 0.0
        st[_scan_kernel.N_PER_KPA] = self._n_per_kpa
        st[_scan_kernel.WINDOW] = self.window
        st[_scan_kernel.EXACT_EVERY] = _EXACT_SUM_EVERY
        self._set(0.0, 0.0, 0.0, 0.0, 0.0)
        self._summary: InsoleSummary | None = _ZERO_SUMMARY

    def _set(self, raw_fz: float, fz: float, my: float, cop_x: float, cop_y: float) -> None:
        # the outputs as floats; ``_in_state``: they are in the scan state instead (written by
        # the estimator's compiled tick, which runs the scan itself), read on demand
        self._raw_fz, self._fz, self._my, self._cop_x, self._cop_y = raw_fz, fz, my, cop_x, cop_y
        self._in_state = False

    def _outputs(self) -> tuple[float, float, float, float, float]:
        if self._in_state:
            self._set(*self._st[_RAW_FZ:_COP_Y1].tolist())
        return self._raw_fz, self._fz, self._my, self._cop_x, self._cop_y

    @property
    def raw_fz_n(self) -> float:
        """The latest scan's plain cell sum (contact detection)."""
        return self._outputs()[0]

    @property
    def fz_n(self) -> float:
        return self._outputs()[1]

    @property
    def my_nm(self) -> float:
        return self._outputs()[2]

    @property
    def cop_x_m(self) -> float:
        return self._outputs()[3]

    @property
    def cop_y_m(self) -> float:
        return self._outputs()[4]

    def scan_input(self, frame: InsoleFrame) -> FloatArray | None:
        """The frame's cells for a compiled scan (C-contiguous float64, the layout's size), or
        None for a repeated sequence number (not counted twice); the caller runs the scan."""
        seq = frame.meta.seq
        if seq == self._last_seq:
            return None
        cells = frame.cells_kpa
        # the usual cells (a float64 ndarray of the layout's size, contiguous) as they are;
        # anything else through asarray and the checks (the same array reaches the scan)
        if not (type(cells) is _NDARRAY and cells.dtype is _F64 and cells.shape == self._cells_shape
                and cells.strides == _F64_STRIDES):
            cells = np.asarray(cells, dtype=float)
            if cells.shape != (self.n_cells,):
                raise ValueError(f"insole frame has {cells.size} cells, layout has {self.n_cells}")
            if not cells.flags.c_contiguous:
                cells = np.ascontiguousarray(cells)
        self._last_seq = seq
        self._summary = None
        self._in_state = True
        return cells

    @property
    def summary(self) -> InsoleSummary:
        """The summary after the last scan (built lazily: the per-tick path reads floats)."""
        if self._summary is None:
            self._summary = InsoleSummary(self.fz_n, self.my_nm, self.cop_x_m, self.cop_y_m)
        return self._summary

    def update(self, frame: InsoleFrame) -> InsoleSummary:
        """Feed a frame; a repeated sequence number is not counted twice."""
        self.ingest(frame)
        return self.summary

    def ingest(self, frame: InsoleFrame) -> None:
        """:meth:`update` without building the summary; read ``fz_n``, ``my_nm``, ``cop_*``."""
        seq = frame.meta.seq
        if seq == self._last_seq:
            return
        cells = np.asarray(frame.cells_kpa, dtype=float)
        if cells.shape != (self.n_cells,):
            raise ValueError(f"insole frame has {cells.size} cells, layout has {self.n_cells}")
        self._last_seq = seq
        if self.compiled:
            flags = cells.flags
            if not (flags.c_contiguous and flags.writeable):  # the scan's signature: a writable array
                cells = np.array(cells)  # (a read-only one was a numba TypeError here)
            st = self._st
            self._scan(cells, self._cells, self._parts, self.weights, st)
            self._set(*st[_RAW_FZ:_COP_Y1].tolist())
            self._summary = None
            return
        head = self._head
        row = self._cells[head]
        np.maximum(cells, 0.0, out=row)
        raw_fz = float(row.sum()) * self._n_per_kpa
        old = self._parts[head]
        ofz, oxf, oyf = old.tolist()
        np.dot(self.weights, row, out=old)  # the new scan's parts replace the oldest's
        fz, xf, yf = old.tolist()
        self._head = (head + 1) % self.window
        self._since_exact += 1
        if self._since_exact >= _EXACT_SUM_EVERY:  # exact sums now and then: no rounding drift
            self._since_exact = 0
            self._s_fz, self._s_xf, self._s_yf = self._parts.sum(axis=0).tolist()
        else:
            self._s_fz += fz - ofz
            self._s_xf += xf - oxf
            self._s_yf += yf - oyf
        if self._count < self.window:
            self._count += 1
        inv = 1.0 / self._count
        fz = self._s_fz * inv
        if fz > 1e-9:
            my = self._s_xf * inv
            self._set(raw_fz, fz, my, my / fz, self._s_yf * inv / fz)
        else:
            self._set(raw_fz, 0.0, 0.0, 0.0, 0.0)
        self._summary = None

    def smoothed_map_kpa(self) -> FloatArray:
        """Smoothed, time-averaged pressure map (kPa per cell), for display (allocates)."""
        count = int(self._st[_scan_kernel.COUNT]) if self.compiled else self._count
        if count == 0:
            return np.zeros(self.n_cells)
        return np.asarray(self.smooth @ (self._cells.sum(axis=0) / count))


class SocketForceEstimator:
    """Moving average of a raw socket-wrench estimate (the force-estimating variant)."""

    def __init__(self, window: int = 30) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        self.window = window
        self._buf: deque[FloatArray] = deque(maxlen=window)
        self._sum = np.zeros(3)

    def reset(self) -> None:
        self._buf.clear()
        self._sum[:] = 0.0

    def update(self, raw: FloatArray) -> FloatArray:
        if len(self._buf) == self.window:
            self._sum -= self._buf[0]
        sample = np.array(raw, dtype=float)
        self._buf.append(sample)
        self._sum += sample
        return self._sum / len(self._buf)


class SocketWrenchObserver:
    """Socket wrench F_f from the dynamics the prosthesis itself measures (the
    force-estimating controller's estimate; docs/decisions/control.md).

    Per tick the residual r = D qdd + H - B u of the five rows of the model, with
    qdd from differenced velocities (in non-stance the base's linear acceleration
    from the IMU's specific force, since the base x/z velocity is not observed there)
    and u the joints' measured torques, is what the external wrenches do:
    r = J_f^T F_f + J_h^T F_g. In non-stance F_g = 0 and the socket rows give F_f
    directly. In stance there are six unknowns (F_f and the ground wrench F_g at the
    sole point) for five rows: the knee and ankle rows are what make the load visible
    (the old estimate discarded them and carried its swing value through stance).
    A rigid sole rolled onto its heel or toe adds one exact row (no ground moment
    about the edge it rests on). With the foot flat one direction stays unobservable:
    a force along the line through the knee and the ankle, felt by neither joint.
    Along that direction the estimate holds its last value (Tikhonov toward the
    previous solution); the QP's free ground wrench absorbs exactly that direction,
    so the knee torque does not depend on it. The raw estimate is then averaged over
    ``window`` ticks (the paper's 30).
    """

    #: Weight of the "hold the previous value" rows relative to the dynamics rows: only
    #: directions with a lever arm below ~1 mm are decided by it.
    HOLD = 1e-3

    def __init__(self, device: DeviceSpec, window: int = 30) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        self.average = SocketForceEstimator(window)
        imu = device.imu
        if imu.link != "socket":
            raise ValueError(f"SocketWrenchObserver needs the IMU on the socket, it is on '{imu.link}'")
        self._imu = (imu.x_m, imu.z_m, imu.pitch_rad)
        self._heel_x, self._toe_x = device.foot.heel_x_m, device.foot.toe_x_m
        self._a = np.zeros((5, 6))
        self._a[0:3, 0:3] = np.eye(3)
        self._m = np.zeros((12, 6))
        self._m[5:11] = self.HOLD * np.eye(6)
        self._b = np.zeros(12)
        self.reset()

    def reset(self) -> None:
        self.average.reset()
        self._z: FloatArray = np.zeros(6)
        self._qd_prev: FloatArray | None = None
        self.raw: FloatArray = np.zeros(3)
        self.ground: FloatArray = np.zeros(3)

    def base_accel_from_imu(self, imu: ImuSample, pitch: float, rate: float, alpha: float) -> tuple[float, float]:
        """Socket-origin (x, z) acceleration from the IMU's specific force (inverse of the
        sensor model: sensor axes to world, add gravity back, remove the mount's lever arm)."""
        mx, mz, mp = self._imu
        ax_s, az_s = float(imu.accel_m_s2[0]), float(imu.accel_m_s2[2])
        th = pitch + mp
        c, s = math.cos(th), math.sin(th)
        ax, az = c * ax_s + s * az_s, -s * ax_s + c * az_s - 9.81
        cb, sb = math.cos(pitch), math.sin(pitch)
        rx, rz = cb * mx + sb * mz, -sb * mx + cb * mz
        return ax - alpha * rz + rate * rate * rx, az + alpha * rx + rate * rate * rz

    def update(self, model: Any, state: EstimatedState, torques_nm: tuple[float, float], dt: float,
               imu: ImuSample | None = None) -> FloatArray:
        """One tick; ``model`` has been computed at the state's (q, qd). Returns the
        averaged F_f (world axes, moment about the socket origin)."""
        qd = state.qd
        qdd = np.zeros(5) if self._qd_prev is None else (qd - self._qd_prev) / dt
        self._qd_prev = qd.copy()
        stance = state.domain == _STANCE
        if not stance and imu is not None and imu.meta.health == _OK:
            alpha = float(qdd[2])
            qdd[0], qdd[1] = self.base_accel_from_imu(imu, float(state.q[2]), float(qd[2]), alpha)
        r = model.D @ qdd + model.H - model.B @ np.asarray(torques_nm, dtype=float)
        if stance:
            a, m, b = self._a, self._m, self._b
            a[:, 3:6] = model.J_h.T
            m[0:5] = a
            b[0:5] = r
            b[5:11] = self.HOLD * self._z
            pitch, knee, ankle = (float(v) for v in state.q[2:5])
            foot = pitch + knee - ankle  # > 0 toe down (docs/conventions.md)
            if abs(foot) > FLAT_FOOT_RAD:
                # no ground moment about the edge the sole rests on: my_sole + (s - p) x f = 0
                px = self._toe_x if foot > 0 else self._heel_x
                c3, s3 = math.cos(pitch + knee - ankle), math.sin(pitch + knee - ankle)
                dx, dz = -px * c3, px * s3  # sole point minus pivot, world axes
                m[11] = (0.0, 0.0, 0.0, dz, -dx, 1.0)
            else:
                m[11] = 0.0
            b[11] = 0.0
            z = np.linalg.lstsq(m, b, rcond=None)[0]
        else:
            z = np.zeros(6)
            z[0:3] = r[0:3]
        self._z = np.asarray(z, dtype=np.float64)
        self.raw = np.array(z[0:3], dtype=np.float64)
        self.ground = np.array(z[3:6], dtype=np.float64)
        return self.average.update(self.raw)


def socket_wrench_world(wrench: Wrench, base_pitch: float, device: DeviceSpec) -> FloatArray:
    """Load-cell wrench (sensor axes) -> F_f (world axes, moment about the socket origin)."""
    mount = device.load_cell
    return np.array(_socket_wrench(wrench, base_pitch, mount.x_m, mount.z_m, mount.pitch_rad))


def _socket_wrench(wrench: Wrench, base_pitch: float, mx: float, mz: float,
                   mpitch: float) -> list[float]:
    th = base_pitch + mpitch
    c, s = math.cos(th), math.sin(th)
    fx = c * wrench.fx_n + s * wrench.fz_n
    fz = -s * wrench.fx_n + c * wrench.fz_n
    cb, sb = math.cos(base_pitch), math.sin(base_pitch)
    rx = cb * mx + sb * mz
    rz = -sb * mx + cb * mz
    return [fx, fz, wrench.my_nm + rz * fx - rx * fz]


def imu_pitch_rad(imu: ImuSample) -> float:
    """:attr:`ImuSample.pitch_rad` in plain floats (same formula)."""
    w, x, y, z = imu.quat_wxyz.tolist()
    return math.atan2(2.0 * (w * y - z * x), 1.0 - 2.0 * (x * x + y * y))


class Estimator:
    """``update(frame) -> EstimatedState`` once per tick (see module docstring).

    The per-tick path works in plain floats with every configuration value cached
    as an attribute at construction (pydantic attribute access and small numpy
    arrays cost more than the arithmetic here); only the output arrays of the
    :class:`EstimatedState` are created per tick, since consumers may keep them.
    """

    def __init__(self, device: DeviceSpec, gait_file: str | None, rate_hz: float,
                 config: EstimationConfig, base_dir: str = "", compiled: bool = True) -> None:
        self.device = device
        self.config = config
        self.dt = 1.0 / rate_hz
        self.gait: Gait | None = load_gait(resolve_gait_path(gait_file, base_dir)) if gait_file else None
        self._lengths = (device.links.socket.length_m, device.links.shank.length_m,
                         device.foot.ankle_height_m)
        lc = device.load_cell
        self._mount = (lc.x_m, lc.z_m, lc.pitch_rad)
        self._imu_offset = device.imu.pitch_rad
        self._pitch_from_imu = config.phase_pitch_source == "imu"
        self._stance_imu = config.stance_pitch_source == "imu"
        self._heel_x, self._toe_x = device.foot.heel_x_m, device.foot.toe_x_m
        self._adapt_swing = config.adapt_swing_duration
        self._contact_raw = config.contact_signal == "raw"
        self._scuff_s = 0.0
        self._pre_swing_fraction = 0.0
        if self.gait is not None:
            ph = self.gait.phase
            self._stance_phase = StancePhase(ph)  # hip_x or socket_x: one function for everyone
            self._stance_s, self._non_stance_s = ph.stance_duration_s, ph.non_stance_duration_s
            self._scuff_s = config.scuff_max_fraction * ph.stance_duration_s
            if config.pre_swing_guard:
                # the gait's non-stance starts at the detected lift-off; until the normative
                # toe-off the trailing toe is still on the ground (docs/decisions/walking.md)
                f = ph.stance_duration_s / (ph.stance_duration_s + ph.non_stance_duration_s)
                self._pre_swing_fraction = max(0.0, (NORMATIVE_STANCE_FRACTION - f) / (1.0 - f))
        self.insole = InsoleProcessor(device, config.insole_sigma_cells, config.insole_window,
                                      head=_scan_kernel.EST_SIZE)
        self.guard = ContactGuard(config.contact_on_n, config.contact_off_n, config.min_domain_s)
        #: the per-tick float work in one compiled call (framework/_estimation_kernel.est_tick,
        #: the same bits; its state lives in ``_es``); False: the Python methods below
        self.compiled = compiled and _scan_kernel.TICK_AGREES and self.insole.compiled
        self._es = self.insole.buffer  # the tick's state first, then the insole's arrays
        k = _scan_kernel
        self._es_q, self._es_qd = self._es[k.E_Q:k.E_Q + 5], self._es[k.E_QD:k.E_QD + 5]
        self._es_socket, self._es_ground = self._es[k.E_SOCKET:k.E_SOCKET + 3], self._es[k.E_GROUND:k.E_GROUND + 3]
        self._es_out = self._es[k.E_STANCE:k.E_SWITCHED + 1]
        # the compiled entry point: every array is this estimator's own or a checked scan
        self._est_tick = _scan_kernel.compiled_entry(_scan_kernel.est_tick)
        self._no_cells = np.zeros(self.insole.n_cells)  # the cells argument when there is no scan
        self.reset()

    def reset(self) -> None:
        self.insole.reset()
        self.guard.reset()
        # q = (x, z, pitch, knee, ankle) and qd, as floats
        self._x = self._z = self._pitch = self._knee = self._ankle = 0.0
        self._vx = self._vz = self._rate = self._kd = self._ad = 0.0
        self._anchor = (0.0, 0.0)       # stance pivot point (x, z) in the world
        self._pivot_x = 0.0             # pivot in the foot frame: heel, sole point (0) or toe
        self._t_switch = -math.inf
        self._t_lift_off = -math.inf    # start of the current non-stance (kept across scuffs)
        self._t_prev = -math.inf
        self._last_stance_s: float | None = None
        self._tau = 0.0
        self._expected_ns = math.nan
        self._trailing = False          # a pre-swing load of the trailing toe is being ignored
        self._reset_compiled()

    def _reset_compiled(self) -> None:
        """The compiled tick's state as :meth:`reset` leaves the Python's, and its constants."""
        k, es = _scan_kernel, self._es
        es[:k.EST_SIZE] = 0.0  # (the insole's part: its own reset)
        es[k.E_T_SWITCH] = es[k.E_T_LIFT_OFF] = es[k.E_T_PREV] = es[k.E_GUARD_T] = -math.inf
        es[k.E_EXPECTED] = math.nan
        es[k.C_LS], es[k.C_LSH], es[k.C_H] = self._lengths
        es[k.C_MX], es[k.C_MZ], es[k.C_MP] = self._mount
        es[k.C_IMU_OFF] = self._imu_offset
        es[k.C_PITCH_IMU], es[k.C_STANCE_IMU] = float(self._pitch_from_imu), float(self._stance_imu)
        es[k.C_HEEL], es[k.C_TOE] = self._heel_x, self._toe_x
        es[k.C_ADAPT], es[k.C_SCUFF], es[k.C_PRE_SWING] = float(self._adapt_swing), self._scuff_s, \
            self._pre_swing_fraction
        if self.gait is not None:
            ph = self._stance_phase
            es[k.C_HAS_GAIT], es[k.C_X0], es[k.C_SPAN], es[k.C_THIGH] = 1.0, ph.x0, ph.span, ph.thigh
            es[k.C_STANCE_S], es[k.C_NS_S] = self._stance_s, self._non_stance_s
        g = self.guard
        es[k.C_ON], es[k.C_OFF], es[k.C_DWELL] = g.on_n, g.off_n, g.min_dwell_s
        es[k.C_DT], es[k.C_FLAT], es[k.C_RAW] = self.dt, FLAT_FOOT_RAD, float(self._contact_raw)
        proc = self.insole
        es[k.C_NCELLS], es[k.C_WINDOW] = proc.n_cells, proc.window
        es[k.C_O_ST], es[k.C_O_W], es[k.C_O_RING], es[k.C_O_PARTS] = proc.offsets
        es[k.E_STANCE], es[k.E_GUARD_T] = float(g.in_contact), g.t_switch_s
        es[k.E_SWITCHES] = g.switches

    # ------------------------------------------------------------------ pieces

    def _sole_offset(self, pitch: float, knee: float, ankle: float,
                     rates: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> tuple[float, float, float, float]:
        """Sole point relative to the socket origin and its velocity (base fixed).

        Closed-form planar chain (a few float ops instead of Pinocchio calls per
        tick); ``tests/control/test_estimation.py`` checks it against the model.
        """
        ls, lsh, h = self._lengths
        a1, a2, a3 = pitch, pitch + knee, pitch + knee - ankle
        r1, r2, r3 = rates[0], rates[0] + rates[1], rates[0] + rates[1] - rates[2]
        s1, c1, s2, c2, s3, c3 = math.sin(a1), math.cos(a1), math.sin(a2), math.cos(a2), math.sin(a3), math.cos(a3)
        x = -ls * s1 - lsh * s2 - h * s3
        z = -ls * c1 - lsh * c2 - h * c3
        vx = -ls * c1 * r1 - lsh * c2 * r2 - h * c3 * r3
        vz = ls * s1 * r1 + lsh * s2 * r2 + h * s3 * r3
        return x, z, vx, vz

    def _sole_x(self, pitch: float, knee: float, ankle: float) -> float:
        """x of :meth:`_sole_offset` alone (the phase needs nothing else)."""
        ls, lsh, h = self._lengths
        a2 = pitch + knee
        return -ls * math.sin(pitch) - lsh * math.sin(a2) - h * math.sin(a2 - ankle)

    def _point_offset(self, px: float, pitch: float, knee: float, ankle: float,
                      rates: tuple[float, float, float]) -> tuple[float, float, float, float]:
        """Sole-plane point ``px`` ahead of the ankle (foot frame) relative to the socket
        origin, and its velocity (base fixed); ``px = 0`` is :meth:`_sole_offset`."""
        x, z, vx, vz = self._sole_offset(pitch, knee, ankle, rates)
        if px == 0.0:
            return x, z, vx, vz
        a3 = pitch + knee - ankle
        r3 = rates[0] + rates[1] - rates[2]
        s3, c3 = math.sin(a3), math.cos(a3)
        return x + px * c3, z - px * s3, vx - px * s3 * r3, vz - px * c3 * r3

    def _pivot(self, pitch: float) -> float:
        """Where a rigid sole rests: heel when toe-up, toe when toe-down, else under the ankle."""
        foot = pitch + self._knee - self._ankle  # > 0: toe down (docs/conventions.md)
        if foot < -FLAT_FOOT_RAD:
            return self._heel_x
        return self._toe_x if foot > FLAT_FOOT_RAD else 0.0

    def _stance_base(self, imu: tuple[float, float] | None) -> None:
        knee, ankle, kd, ad = self._knee, self._ankle, self._kd, self._ad
        if self._stance_imu and imu is not None:
            # The foot rolls over heel and toe: foot-flat kinematics would misread the socket
            # pitch by the foot's own pitch (0.2 rad at heel strike, more at push-off).
            pitch, rate = imu
        else:
            pitch, rate = ankle - knee, ad - kd  # foot flat: phi + knee - ankle = 0
        px = self._pivot(pitch) if self._stance_imu and imu is not None else 0.0
        ox, oz, vx, vz = self._point_offset(px, pitch, knee, ankle, (rate, kd, ad))
        if px != self._pivot_x:  # rolled onto another point: anchor it where it is now
            self._anchor = (self._x + ox, self._z + oz)
            self._pivot_x = px
        # the pivot is at rest on the ground: base = anchor - offset, v_base = -v_offset
        self._x, self._z, self._pitch = self._anchor[0] - ox, self._anchor[1] - oz, pitch
        self._vx, self._vz, self._rate = -vx, -vz, rate

    def _imu_pitch(self, frame: SensorFrame) -> tuple[float, float] | None:
        imu = frame.imu
        if imu is None or imu.meta.health != _OK:
            return None
        return imu_pitch_rad(imu) - self._imu_offset, float(imu.gyro_rad_s[1])

    def _phase(self, stance: bool, t: float, imu: tuple[float, float] | None) -> float:
        if self.gait is None:
            return 0.0
        expected = self._non_stance_s
        if self._adapt_swing and self._last_stance_s is not None:
            expected *= self._last_stance_s / self._stance_s
        self._expected_ns = expected  # the QP's swing tau-dot uses the same duration
        if stance:
            pitch = imu[0] if self._pitch_from_imu and imu is not None else self._pitch
            return self._stance_phase.tau(-self._sole_x(pitch, self._knee, self._ankle), pitch)
        return min(1.0, max(0.0, (t - self._t_switch) / expected))

    def _read_joints(self, frame: SensorFrame, reasons: list[str]) -> None:
        joints = frame.joints
        js = joints.get("knee")
        if js is not None and js.meta.health == _OK:
            self._knee, self._kd = js.position_rad, js.velocity_rad_s
        else:
            reasons.append(_joint_reason("knee", js))
        js = joints.get("ankle")
        if js is not None and js.meta.health == _OK:
            self._ankle, self._ad = js.position_rad, js.velocity_rad_s
        else:
            reasons.append(_joint_reason("ankle", js))

    # ------------------------------------------------------------------ tick

    def _update_python(self, frame: SensorFrame) -> EstimatedState:
        """:meth:`update` without the compiled tick (``compiled=False``, or the kernel's
        import-time check failed): the same bits."""
        t = frame.t_s
        reasons: list[str] = []
        self._read_joints(frame, reasons)
        ins = frame.insole
        if ins is None or ins.meta.health != _OK:
            reasons.append("insole missing" if ins is None else f"insole {ins.meta.health.name.lower()}")
            ground = _NAN3_LIST
        else:
            proc = self.insole
            proc.ingest(ins)
            ground = [math.nan, proc.fz_n, -proc.my_nm]  # pitch moment about +y
            was_stance = self.guard.in_contact
            # raw: the latest scan's load, a scan ahead of the moving average (opt-in, walking.md)
            fz = proc.raw_fz_n if self._contact_raw else proc.fz_n
            free = was_stance or not self._pre_swing_fraction or not self._trailing_toe(fz, t)
            if free and self.guard.update(fz, t):
                self._on_switch(t, was_stance)
        stance = self.guard.in_contact
        imu = self._imu_pitch(frame)
        if stance:
            self._stance_base(imu)
        elif imu is None:
            reasons.append("imu missing" if frame.imu is None else "imu unhealthy")
        else:
            self._pitch, self._rate = imu
            dt = t - self._t_prev if math.isfinite(self._t_prev) else self.dt
            self._x += self._vx * dt
            self._z += self._vz * dt
        self._t_prev = t
        lc = frame.load_cell
        if lc is not None and lc.meta.health == _OK:
            mx, mz, mp = self._mount
            socket = _socket_wrench(lc, self._pitch, mx, mz, mp)
        else:
            socket = _NAN3_LIST
        self._tau = self._phase(stance, t, imu)
        return EstimatedState(t, np.array([self._x, self._z, self._pitch, self._knee, self._ankle]),
                              np.array([self._vx, self._vz, self._rate, self._kd, self._ad]),
                              _STANCE if stance else _NON_STANCE, self._tau, np.array(socket),
                              np.array(ground), stance, valid=not reasons, reason="; ".join(reasons),
                              non_stance_duration_s=self._expected_ns)

    def update(self, frame: SensorFrame) -> EstimatedState:
        """This tick's state from ``frame``. The float work is in ``est_tick``; the frame's
        reads, the health checks, the reasons and the insole scan stay here (the same order
        of effects as :meth:`_update_python`, which runs without the compiled parts; the
        compiled path is this method itself, not a call from it: one frame less per tick)."""
        if not (self.compiled and self.insole.compiled):  # (the tick runs the compiled scan)
            return self._update_python(frame)
        t = frame.t_s
        reasons: list[str] = []
        joints = frame.joints
        js = joints.get("knee")
        if js is not None and js.meta.health == _OK:
            k_ok, knee, kd = 1.0, js.position_rad, js.velocity_rad_s
        else:
            k_ok, knee, kd = 0.0, 0.0, 0.0
            reasons.append(_joint_reason("knee", js))
        js = joints.get("ankle")
        if js is not None and js.meta.health == _OK:
            a_ok, ankle, ad = 1.0, js.position_rad, js.velocity_rad_s
        else:
            a_ok, ankle, ad = 0.0, 0.0, 0.0
            reasons.append(_joint_reason("ankle", js))
        ins = frame.insole
        proc = self.insole
        cells = self._no_cells
        if ins is None or ins.meta.health != _OK:
            reasons.append("insole missing" if ins is None else f"insole {ins.meta.health.name.lower()}")
            i_ok = new = 0.0
        else:
            i_ok = 1.0
            c = proc.scan_input(ins)
            if c is None:  # a repeated scan
                new = 0.0
            else:
                new, cells = 1.0, c
        imu = frame.imu
        if imu is not None and imu.meta.health == _OK:
            m_ok = 1.0
            w, x, y, z = imu.quat_wxyz.tolist()
            gy = imu.gyro_rad_s.item(1)  # = float(gyro[1]), without the numpy scalar
        else:
            m_ok = w = x = y = z = gy = 0.0
        lc = frame.load_cell
        if lc is not None and lc.meta.health == _OK:
            l_ok, lfx, lfz, lmy = 1.0, lc.fx_n, lc.fz_n, lc.my_nm
        else:
            l_ok = lfx = lfz = lmy = 0.0
        self._est_tick(self._es, cells, t, k_ok, knee, kd, a_ok, ankle, ad, i_ok, new, m_ok, w, x, y, z, gy,
                       l_ok, lfx, lfz, lmy)
        st, tau, expected, switched = self._es_out.tolist()
        stance = st != 0.0
        if switched:  # the guard object follows the compiled guard (read by no tick)
            g, k = self.guard, _scan_kernel
            g.in_contact, g.t_switch_s, g.switches = stance, float(self._es[k.E_GUARD_T]), int(self._es[k.E_SWITCHES])
        if not stance and not m_ok:
            reasons.append("imu missing" if imu is None else "imu unhealthy")
        # every field positional (keywords cost ~0.7 us more; the field order is pinned by
        # tests/foundation/test_estimation_kernel.py)
        return EstimatedState(t, self._es_q.copy(), self._es_qd.copy(), _STANCE if stance else _NON_STANCE, tau,
                              self._es_socket.copy(), self._es_ground.copy(), stance, not reasons,
                              "; ".join(reasons) if reasons else "", expected)

    def _trailing_toe(self, fz: float, t: float) -> bool:
        """True while a load that rose in pre-swing is ignored: the trailing toe pushing off,
        not a foot strike, until the load falls below the lift-off threshold again, or until
        a contact longer than a scuff has outlasted the pre-swing window: a load still on by then
        is a foot on the ground (an early landing, a dragged toe), never a whole ignored stance."""
        expected = self._expected_ns if math.isfinite(self._expected_ns) else self._non_stance_s
        window = self._pre_swing_fraction * expected
        if self._trailing:
            if t - self._t_lift_off >= window + self._scuff_s:
                self._trailing = False
                return False
            self._trailing = fz >= self.guard.off_n
            return True
        if fz > self.guard.on_n and t - self._t_lift_off < window:
            self._trailing = True
            return True
        return False

    def _on_switch(self, t: float, was_stance: bool) -> None:
        if was_stance:
            held = t - self._t_switch if math.isfinite(self._t_switch) else None
            if held is not None and held < self._scuff_s and math.isfinite(self._t_lift_off):
                # a scuff or bounce, not a stance: the non-stance it interrupted goes on
                self._t_switch = self._t_lift_off
                return
            self._last_stance_s = held
            self._t_lift_off = t
        else:
            # foot strike: anchor the touching point (heel, sole or toe) where it is (ground z = 0)
            px = self._pivot(self._pitch) if self._stance_imu else 0.0
            ox = self._point_offset(px, self._pitch, self._knee, self._ankle, (0.0, 0.0, 0.0))[0]
            self._anchor = (self._x + ox, 0.0)
            self._pivot_x = px
        self._t_switch = t


def _joint_reason(name: str, js: JointState | None) -> str:
    return f"joint {name} {'missing' if js is None else js.meta.health.name.lower()}"
