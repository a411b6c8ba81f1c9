"""Simulated devices: the same device interfaces as the real drivers, reading
the world through :class:`hal.interfaces.WorldSensors` (so the sensor models
exist once, shared with the wire-level emulators).

Each device samples the world in ``poll()`` (called by
:meth:`HardwareLayer.read` once per tick) and ``latest()`` returns that
sample. Sample and receive times are on the world clock.
"""

from __future__ import annotations

import math

import numpy as np

from framework.insole import InsoleLayout
from framework.signals import (
    DeviceHealth,
    FloatArray,
    Health,
    ImuSample,
    InsoleFrame,
    JointState,
    SampleMeta,
    Wrench,
)
from hal.interfaces import Imu, Insole, JointActuator, LoadCell, WorldSensors, ok_health


class _Counted:
    """Sequence / age bookkeeping shared by the simulated devices."""

    def __init__(self, rate_hz: float, stale_after_s: float) -> None:
        self.rate_hz = rate_hz
        self.stale_after_s = stale_after_s
        self.received = 0
        self.t_sample = -math.inf

    def counted_health(self, name: str, now_s: float) -> DeviceHealth:
        received = self.received
        age = now_s - self.t_sample if received else math.inf
        if age <= self.stale_after_s:  # every tick of a healthy device: ok_health's result, built directly
            return DeviceHealth(name, Health.OK, self.rate_hz, age, received, 0, 0, "")
        return ok_health(name, self.rate_hz, age, received, stale_after_s=self.stale_after_s)


class SimJoint(JointActuator):
    """A drive: torque command in, encoder position / velocity and drive torque out."""

    def __init__(self, name: str, world: WorldSensors, rate_hz: float, stale_after_s: float) -> None:
        super().__init__(name)
        self.world = world
        self.enabled = False
        self.count = _Counted(rate_hz, stale_after_s)
        self._latest: JointState | None = None

    def start(self) -> None:
        pass

    def stop(self) -> None:
        self.disable()

    def enable(self) -> None:
        self.enabled = True

    def disable(self) -> None:
        self.enabled = False
        self.world.set_joint_torque(self.name, 0.0)

    def poll(self, now_s: float) -> None:
        t_sample, position, velocity, torque = self.world.joint_reading(self.name)
        self.count.received += 1
        self.count.t_sample = t_sample
        self._latest = JointState(self.name, position, velocity, torque,
                                  SampleMeta(t_sample, self.world.now_s(), self.count.received))

    def latest(self) -> JointState | None:
        return self._latest

    def command_torque(self, torque_nm: float, now_s: float) -> None:
        self.world.set_joint_torque(self.name, float(torque_nm) if self.enabled else 0.0)

    def health(self, now_s: float) -> DeviceHealth:
        return self.count.counted_health(self.name, now_s)


class SimLoadCell(LoadCell):
    """Six-axis load cell sampled once per tick (the human's wrench on the
    prosthesis, in the sensor frame)."""

    def __init__(self, world: WorldSensors, rate_hz: float, stale_after_s: float,
                 name: str = "load_cell") -> None:
        super().__init__(name)
        self.world = world
        self.count = _Counted(rate_hz, stale_after_s)
        self.offset = np.zeros(6)
        self._raw = np.zeros(6)
        self._latest: Wrench | None = None

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def zero(self) -> None:
        self.offset = self._raw.copy()

    def poll(self, now_s: float) -> None:
        t_sample, values = self.world.load_cell_reading()
        self._raw = np.asarray(values, dtype=float)
        fx, fy, fz, mx, my, mz = (self._raw - self.offset).tolist()
        self.count.received += 1
        self.count.t_sample = t_sample
        self._latest = Wrench(fx, fy, fz, mx, my, mz,
                              SampleMeta(t_sample, self.world.now_s(), self.count.received))

    def latest(self) -> Wrench | None:
        return self._latest

    def health(self, now_s: float) -> DeviceHealth:
        return self.count.counted_health(self.name, now_s)


def summary_weights(layout: InsoleLayout) -> FloatArray:
    """Rows (A, A x, A y) x 1e3 per cell: Fz, My and the lateral moment of a map in kPa."""
    area = 1e3 * layout.cell_area_m2
    return np.vstack([np.full(layout.n_cells, area), area * layout.x_m, area * layout.y_m])


def insole_frame(cells_kpa: np.ndarray, layout: InsoleLayout, full_scale_kpa: float,
                 meta: SampleMeta, weights: FloatArray | None = None) -> InsoleFrame:
    """Fz = sum p A, my = sum p A x (= Fz CoP_x, positive with the CoP ahead of
    the ankle), CoP in the foot frame; NaN CoP when unloaded. ``weights`` is
    :func:`summary_weights` of ``layout`` (computed here when not given)."""
    rows = summary_weights(layout) if weights is None else weights
    fz, my, mx = np.dot(rows, cells_kpa).tolist()
    cop_x = my / fz if fz > 0.0 else math.nan
    cop_y = mx / fz if fz > 0.0 else math.nan
    saturated = bool(cells_kpa.max() >= full_scale_kpa)
    return InsoleFrame(cells_kpa.copy(), fz, my, cop_x, cop_y, meta, saturated)


class SimInsole(Insole):
    """Pressure insole: scans on its own clock, delivered after its delay."""

    def __init__(self, world: WorldSensors, layout: InsoleLayout, full_scale_kpa: float,
                 rate_hz: float, delay_s: float, stale_after_s: float, name: str = "insole") -> None:
        super().__init__(name)
        self.world = world
        self.layout = layout
        self.full_scale_kpa = full_scale_kpa
        self._weights = summary_weights(layout)
        self.delay_s = delay_s
        self.count = _Counted(rate_hz, stale_after_s)
        self._seq = -1
        self._latest: InsoleFrame | None = None

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def poll(self, now_s: float) -> None:
        seq, t_sample, cells = self.world.insole_reading()
        if seq < 0 or seq == self._seq:
            return
        self._seq = seq
        self.count.received += 1
        self.count.t_sample = t_sample
        meta = SampleMeta(t_sample, t_sample + self.delay_s, seq)
        self._latest = insole_frame(np.asarray(cells, dtype=float), self.layout, self.full_scale_kpa, meta,
                                    self._weights)

    def latest(self) -> InsoleFrame | None:
        return self._latest

    def health(self, now_s: float) -> DeviceHealth:
        return self.count.counted_health(self.name, now_s)


class SimImu(Imu):
    """IMU on the socket, streaming at its own rate."""

    def __init__(self, world: WorldSensors, rate_hz: float, delay_s: float, stale_after_s: float,
                 name: str = "imu") -> None:
        super().__init__(name)
        self.world = world
        self.delay_s = delay_s
        self.count = _Counted(rate_hz, stale_after_s)
        self._seq = -1
        self._latest: ImuSample | None = None

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def poll(self, now_s: float) -> None:
        seq, t_sample, quat, gyro, accel = self.world.imu_reading()
        if seq < 0 or seq == self._seq:
            return
        self._seq = seq
        self.count.received += 1
        self.count.t_sample = t_sample
        self._latest = ImuSample(np.array(quat), np.array(gyro), np.array(accel),
                                 SampleMeta(t_sample, t_sample + self.delay_s, seq))

    def latest(self) -> ImuSample | None:
        return self._latest

    def health(self, now_s: float) -> DeviceHealth:
        return self.count.counted_health(self.name, now_s)
