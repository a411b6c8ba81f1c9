"""The simulated world shared by emulator threads, advanced in real time.

Emulators read the world from their own threads while a runner thread moves
it forward, so every access goes through one lock (:class:`LockedWorld`).
:class:`RealTimeWorld` is what the emulated HAL exposes as ``world``: it has
``start``/``stop``/``truth``/``drain_events`` but no ``advance``, so the loop's
``HardwareLayer.advance`` is a no-op there - the world follows the wall clock.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from framework.signals import FloatArray
from hal.transports.receiver import ReceiverThread

log = logging.getLogger(__name__)


class LockedWorld:
    """WorldSensors behind one lock (plus the world's ``advance``)."""

    def __init__(self, world: Any) -> None:
        self.inner = world
        self.lock = threading.RLock()

    def now_s(self) -> float:
        with self.lock:
            return float(self.inner.now_s())

    def joint_reading(self, name: str) -> tuple[float, float, float, float]:
        with self.lock:
            reading: tuple[float, float, float, float] = self.inner.joint_reading(name)
            return reading

    def set_joint_torque(self, name: str, torque_nm: float) -> None:
        with self.lock:
            self.inner.set_joint_torque(name, torque_nm)

    def load_cell_reading(self) -> tuple[float, FloatArray]:
        with self.lock:
            reading: tuple[float, FloatArray] = self.inner.load_cell_reading()
            return reading

    def insole_reading(self) -> tuple[int, float, FloatArray]:
        with self.lock:
            reading: tuple[int, float, FloatArray] = self.inner.insole_reading()
            return reading

    def imu_reading(self) -> tuple[int, float, FloatArray, FloatArray, FloatArray]:
        with self.lock:
            reading: tuple[int, float, FloatArray, FloatArray, FloatArray] = self.inner.imu_reading()
            return reading

    def advance(self, t_next_s: float) -> None:
        with self.lock:
            self.inner.advance(t_next_s)


class RealTimeWorld:
    """Runs ``world.advance`` on a thread so world time follows the wall clock.

    ``step_s`` is how far the world moves per lock hold (short, so emulators
    and the loop are not held up); ``on_start``/``on_stop`` start and stop the
    emulators with the world; ``event_sources`` are drained into the record.
    """

    def __init__(self, world: LockedWorld, step_s: float = 0.001,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.world = world
        self.step_s = step_s
        self._clock = clock
        self._runner = ReceiverThread("world-realtime", self._step)
        self._t_wall0 = 0.0
        self._t_world0 = 0.0
        self.on_start: list[Callable[[], None]] = []
        self.on_stop: list[Callable[[], None]] = []
        self.event_sources: list[Callable[[], list[tuple[str, str]]]] = []
        self.lag_events = 0
        self.max_lag_s = 0.0
        self.yield_s = 5e-5

    def start(self) -> None:
        if self._runner.running:
            return
        self._t_wall0 = self._clock()
        self._t_world0 = self.world.now_s()
        self._runner.start()
        for hook in self.on_start:
            hook()

    def stop(self) -> None:
        for hook in self.on_stop:
            try:
                hook()
            except Exception as exc:  # stopping must reach every emulator
                log.warning("emulator stop failed: %s", exc)
        self._runner.stop(2.0)

    def _step(self) -> None:
        target = self._t_world0 + (self._clock() - self._t_wall0)
        now = self.world.now_s()
        lag = target - now
        if lag > 0.05:
            self.lag_events += 1
            self.max_lag_s = max(self.max_lag_s, lag)
        if lag >= self.step_s:
            # whole steps only: tiny advances would spin and hold the GIL
            self.world.advance(now + self.step_s)
            # Python locks are not fair: yield so emulators waiting on the
            # lock get it between steps even while the world catches up.
            time.sleep(self.yield_s)
        else:
            self._runner.wait(self.step_s - lag)

    def truth(self) -> dict[str, Any] | None:
        # Lock-free: the world swaps in a new snapshot reference per advance, so the
        # loop never waits behind a plant step (the snapshot is <= step_s old).
        inner = self.world.inner
        if hasattr(inner, "truth"):
            result: dict[str, Any] = inner.truth()
            return result
        return None

    def drain_events(self) -> list[tuple[str, str]]:
        events: list[tuple[str, str]] = []
        inner = self.world.inner
        if hasattr(inner, "drain_events"):
            events += inner.drain_events()  # an atomic list swap in the world
        for source in self.event_sources:
            events += source()
        return events
