"""State estimation of the prosthesis equivalent subsystem (paper section III-B).

Per tick: joints from the encoders; the floating base from the stance foot
(foot flat, inverse kinematics) in stance and from the IMU pitch and rate in
non-stance; the domain from the insole force with hysteresis; the phase tau;
the insole processed as in the paper (Gaussian spatial smoothing, then a moving
average in time) to Fz, My and CoP; and the socket wrench F_f in world axes from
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

import numpy as np

from framework.config.device import DeviceSpec
from framework.config.estimation import EstimationConfig
from framework.gait import (
    ContactGuard,
    Gait,
    load_gait,
    non_stance_phase,
    resolve_gait_path,
    stance_phase,
)
from framework.insole import insole_layout
from framework.signals import (
    JOINT_NAMES,
    Domain,
    EstimatedState,
    FloatArray,
    Health,
    InsoleFrame,
    SensorFrame,
    Wrench,
)

NAN3 = np.full(3, math.nan)


@dataclass(frozen=True, slots=True)
class InsoleSummary:
    fz_n: float
    my_nm: float
    cop_x_m: float
    cop_y_m: float


class InsoleProcessor:
    """Gaussian smoothing over the cell grid, moving average over scans, summary."""

    def __init__(self, device: DeviceSpec, sigma_cells: float, window: int) -> None:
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
        self.window = window
        self._buf = np.zeros((window, layout.n_cells))
        self._sum = np.zeros(layout.n_cells)
        self._count = 0
        self._head = 0
        self._last_seq = -1
        self.summary = InsoleSummary(0.0, 0.0, 0.0, 0.0)

    def reset(self) -> None:
        self._buf[:] = 0.0
        self._sum[:] = 0.0
        self._count = self._head = 0
        self._last_seq = -1
        self.summary = InsoleSummary(0.0, 0.0, 0.0, 0.0)

    def update(self, frame: InsoleFrame) -> InsoleSummary:
        """Feed a frame; a repeated sequence number is not counted twice."""
        if frame.meta.seq == self._last_seq:
            return self.summary
        cells = np.asarray(frame.cells_kpa, dtype=float)
        if cells.shape != self._sum.shape:
            raise ValueError(f"insole frame has {cells.size} cells, layout has {self._sum.size}")
        self._last_seq = frame.meta.seq
        smoothed = self.smooth @ np.maximum(cells, 0.0)
        self._sum -= self._buf[self._head]
        self._buf[self._head] = smoothed
        self._sum += smoothed
        self._head = (self._head + 1) % self.window
        self._count = min(self._count + 1, self.window)
        pressure_pa = self._sum * (1000.0 / self._count)
        force = pressure_pa * self.area_m2
        fz = float(force.sum())
        my = float(force @ self.x)
        if fz > 1e-9:
            self.summary = InsoleSummary(fz, my, my / fz, float(force @ self.y) / fz)
        else:
            self.summary = InsoleSummary(0.0, 0.0, 0.0, 0.0)
        return self.summary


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


def socket_wrench_world(wrench: Wrench, base_pitch: float, device: DeviceSpec) -> FloatArray:
    """Load-cell wrench (sensor axes) -> F_f (world axes, moment about the socket origin)."""
    mount = device.load_cell
    th = base_pitch + mount.pitch_rad
    c, s = math.cos(th), math.sin(th)
    fx = c * wrench.fx_n + s * wrench.fz_n
    fz = -s * wrench.fx_n + c * wrench.fz_n
    cb, sb = math.cos(base_pitch), math.sin(base_pitch)
    rx = cb * mount.x_m + sb * mount.z_m
    rz = -sb * mount.x_m + cb * mount.z_m
    return np.array([fx, fz, wrench.my_nm + rz * fx - rx * fz])


class Estimator:
    """``update(frame) -> EstimatedState`` once per tick (see module docstring)."""

    def __init__(self, device: DeviceSpec, gait_file: str | None, rate_hz: float,
                 config: EstimationConfig, base_dir: str = "") -> None:
        self.device = device
        self.config = config
        self.dt = 1.0 / rate_hz
        self.gait: Gait | None = load_gait(resolve_gait_path(gait_file, base_dir)) if gait_file else None
        self._lengths = (device.links.socket.length_m, device.links.shank.length_m,
                         device.foot.ankle_height_m)
        self.insole = InsoleProcessor(device, config.insole_sigma_cells, config.insole_window)
        self.guard = ContactGuard(config.contact_on_n, config.contact_off_n, config.min_domain_s)
        self.reset()

    def reset(self) -> None:
        self.insole.reset()
        self.guard.reset()
        self._q = np.zeros(5)
        self._qd = np.zeros(5)
        self._anchor = np.zeros(2)       # stance sole point (x, z) in the world
        self._t_switch = -math.inf
        self._t_prev = -math.inf
        self._last_stance_s: float | None = None
        self._tau = 0.0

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

    def _stance_base(self, knee: float, ankle: float, kd: float, ad: float) -> None:
        pitch, rate = ankle - knee, ad - kd  # foot flat: phi + knee - ankle = 0
        sx, sz, vx, vz = self._sole_offset(pitch, knee, ankle, (rate, kd, ad))
        # the sole point is at rest on the ground: base = anchor - offset, v_base = -v_offset
        self._q[0], self._q[1], self._q[2] = self._anchor[0] - sx, self._anchor[1] - sz, pitch
        self._qd[0], self._qd[1], self._qd[2] = -vx, -vz, rate

    def _imu_pitch(self, frame: SensorFrame) -> tuple[float, float] | None:
        imu = frame.imu
        if imu is None or imu.meta.health != Health.OK:
            return None
        return imu.pitch_rad - self.device.imu.pitch_rad, imu.pitch_rate_rad_s

    def _phase(self, domain: Domain, t: float, imu: tuple[float, float] | None) -> float:
        gait = self.gait
        if gait is None:
            return 0.0
        ph = gait.phase
        if domain == Domain.STANCE:
            pitch = float(self._q[2])
            if self.config.phase_pitch_source == "imu" and imu is not None:
                pitch = imu[0]
            sx = self._sole_offset(pitch, float(self._q[3]), float(self._q[4]))[0]
            return stance_phase(-sx, ph)
        expected = ph.non_stance_duration_s
        if self.config.adapt_swing_duration and self._last_stance_s is not None:
            expected *= self._last_stance_s / ph.stance_duration_s
        return non_stance_phase(t - self._t_switch, expected)

    # ------------------------------------------------------------------ tick

    def update(self, frame: SensorFrame) -> EstimatedState:
        t = frame.t_s
        reasons: list[str] = []
        for offset, name in enumerate(JOINT_NAMES):
            js = frame.joints.get(name)
            if js is None or js.meta.health != Health.OK:
                reasons.append(f"joint {name} {'missing' if js is None else js.meta.health.name.lower()}")
                continue
            self._q[3 + offset] = js.position_rad
            self._qd[3 + offset] = js.velocity_rad_s
        ground = NAN3.copy()
        ins = frame.insole
        if ins is None or ins.meta.health != Health.OK:
            reasons.append("insole missing" if ins is None else f"insole {ins.meta.health.name.lower()}")
        else:
            summary = self.insole.update(ins)
            ground[1], ground[2] = summary.fz_n, -summary.my_nm  # pitch moment about +y
            was_stance = self.guard.in_contact
            if self.guard.update(summary.fz_n, t):
                self._on_switch(t, was_stance)
        domain = self.guard.domain
        imu = self._imu_pitch(frame)
        knee, ankle = float(self._q[3]), float(self._q[4])
        if domain == Domain.STANCE:
            self._stance_base(knee, ankle, float(self._qd[3]), float(self._qd[4]))
        elif imu is None:
            reasons.append("imu missing" if frame.imu is None else "imu unhealthy")
        else:
            self._q[2], self._qd[2] = imu
            dt = t - self._t_prev if math.isfinite(self._t_prev) else self.dt
            self._q[0:2] += self._qd[0:2] * dt
        self._t_prev = t
        lc = frame.load_cell
        socket = NAN3.copy()
        if lc is not None and lc.meta.health == Health.OK:
            socket = socket_wrench_world(lc, float(self._q[2]), self.device)
        self._tau = self._phase(domain, t, imu)
        return EstimatedState(t, self._q.copy(), self._qd.copy(), domain, self._tau, socket, ground,
                              domain == Domain.STANCE, valid=not reasons, reason="; ".join(reasons))

    def _on_switch(self, t: float, was_stance: bool) -> None:
        if was_stance:
            self._last_stance_s = t - self._t_switch if math.isfinite(self._t_switch) else None
        else:
            # foot strike: anchor the stance foot under the current sole estimate (ground at z = 0)
            sx = self._sole_offset(float(self._q[2]), float(self._q[3]), float(self._q[4]))[0]
            self._anchor[:] = (self._q[0] + sx, 0.0)
        self._t_switch = t
