"""A small deterministic stand-in for the simulated world (a test double of
the plant, not of any transport): joints follow a sine, torque commands
integrate into a simple second-order joint, sensors are analytic functions of
time. The transports and drivers under test are the real ones."""

from __future__ import annotations

import math

import numpy as np

from framework.config.device import InsoleGeometry
from framework.insole import insole_layout
from framework.signals import FloatArray


class WorldDouble:
    def __init__(self, insole_rate_hz: float = 200.0, imu_rate_hz: float = 750.0) -> None:
        self.t = 0.0
        self.torque: dict[str, float] = {"knee": 0.0, "ankle": 0.0}
        self.torque_log: list[tuple[float, str, float]] = []
        self.q = {"knee": 0.3, "ankle": -0.1}
        self.qd = {"knee": 0.0, "ankle": 0.0}
        self.insole_rate_hz = insole_rate_hz
        self.imu_rate_hz = imu_rate_hz
        self.layout = insole_layout(InsoleGeometry())
        self.advances = 0
        self._lc_reads = 0

    # WorldSensors ---------------------------------------------------------------
    def now_s(self) -> float:
        return self.t

    def joint_reading(self, name: str) -> tuple[float, float, float, float]:
        return self.t, self.q[name], self.qd[name], self.torque[name]

    def set_joint_torque(self, name: str, torque_nm: float) -> None:
        self.torque[name] = torque_nm
        self.torque_log.append((self.t, name, torque_nm))

    def load_cell_reading(self) -> tuple[float, FloatArray]:
        # a real cell is never bit-identical twice (noise); the counter term stands in for it
        self._lc_reads += 1
        s = math.sin(2 * math.pi * self.t)
        return self.t, np.array([10.0 * s, 1.0, -600.0 + 50 * s + 1e-3 * (self._lc_reads % 7), 0.5,
                                 3.0 * s, 0.1])

    def insole_reading(self) -> tuple[int, float, FloatArray]:
        n = int(self.t * self.insole_rate_hz)
        t_sample = n / self.insole_rate_hz
        cells = 50.0 + 40.0 * np.sin(self.layout.x_m * 20.0 + t_sample)
        return n, t_sample, np.clip(cells, 0.0, None)

    def imu_reading(self) -> tuple[int, float, FloatArray, FloatArray, FloatArray]:
        n = int(self.t * self.imu_rate_hz)
        pitch = 0.2 * math.sin(self.t)
        quat = np.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
        return n, self.t, quat, np.array([0.0, 0.2 * math.cos(self.t), 0.0]), np.array([0.0, 0.0, 9.81])

    # plant ----------------------------------------------------------------------
    def advance(self, t_next_s: float) -> None:
        dt = max(t_next_s - self.t, 0.0)
        for name in self.q:
            self.qd[name] += dt * (self.torque[name] - 5.0 * self.qd[name])
            self.q[name] += dt * self.qd[name]
        self.t = t_next_s
        self.advances += 1

    def truth(self) -> dict[str, float]:
        return {"t_s": self.t, "knee": self.q["knee"]}
