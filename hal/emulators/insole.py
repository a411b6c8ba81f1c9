"""Insole emulator: the real sender program fed by the simulated world."""

from __future__ import annotations

import time

import numpy as np

from hal.insole_sender import Scan
from hal.interfaces import WorldSensors


class WorldInsoleSource:
    """Scans of the world's insole model, stamped on the wall clock.

    World time follows the wall clock in emulated mode, so a scan taken
    ``world.now_s() - t_sample_s`` ago was taken that long before now.
    """

    def __init__(self, world: WorldSensors) -> None:
        self.world = world

    def read(self) -> Scan | None:
        number, t_sample_s, cells = self.world.insole_reading()
        age_s = max(self.world.now_s() - t_sample_s, 0.0)
        return Scan(int(number), time.time_ns() - int(age_s * 1e9), np.asarray(cells, dtype=np.float64))
