"""The emulator process's device clock: timed work on absolute deadlines.

Real devices sample on their own clocks. Here one thread stands in for all of
them: every task (IMU stream, insole sender, ...) has a period and an absolute
deadline ``t0 + k * period``; the thread sleeps in the kernel until the
earliest one, moves the simulated world to that instant (world time follows
the wall clock) and runs every task due within a small batch window.
Deadlines never drift with the work done; a task that falls more than
``max_behind`` periods behind skips ahead (counted, never a burst).

Aligning a task to the world's own sample instants (``align_world_s``) puts
each deadline just after a new sample, so a 750 Hz IMU task sends every world
IMU sample exactly once.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hal.transports.receiver import ReceiverThread

log = logging.getLogger(__name__)
#: Tasks due this close to the earliest run in the same wake-up.
BATCH_S = 2e-4
LATE_S = 1e-3


@dataclass
class PeriodicTask:
    name: str
    period_s: float
    fn: Callable[[], None]
    align_world_s: float | None = None
    next_s: float = math.inf  # wall deadline (clock time)
    runs: int = 0
    skipped: int = 0
    late: int = 0
    max_late_s: float = 0.0
    failures: int = 0



class DeviceClock:
    """Runs periodic tasks on absolute deadlines and keeps ``world`` at wall time.

    ``world`` needs ``now_s()`` and ``advance(t)`` (a :class:`LockedWorld`);
    with ``world=None`` the tasks run without a world (tests of a single emulator).
    """

    def __init__(self, world: Any = None, world_period_s: float = 0.002,
                 clock: Callable[[], float] = time.monotonic, max_behind: int = 5) -> None:
        self.world = world
        self._clock = clock
        self.max_behind = max_behind
        self.tasks: list[PeriodicTask] = []
        self._runner = ReceiverThread("device-clock", self._step)
        self._started = False
        self._wall0 = 0.0
        self._world0 = 0.0
        self.world_lag_s = 0.0
        self.max_world_lag_s = 0.0
        self.wakeups = 0
        self._world_task: PeriodicTask | None = None
        #: (seconds since start, task, lateness s) of the latest runs late by over 5 ms
        self.late_log: deque[tuple[float, str, float]] = deque(maxlen=50)
        if world is not None:
            # the world moves at least this often even when no sensor task is due
            self._world_task = self.every("world", world_period_s, lambda: None)

    def every(self, name: str, period_s: float, fn: Callable[[], None],
              align_world_s: float | None = None) -> PeriodicTask:
        if period_s <= 0.0:
            raise ValueError(f"device clock task '{name}': period must be positive, got {period_s}")
        task = PeriodicTask(name, period_s, fn, align_world_s)
        if self._started:
            task.next_s = self._first_deadline(task, self._clock())
        self.tasks.append(task)
        return task

    def retime(self, task: PeriodicTask, period_s: float) -> None:
        """A new period (e.g. the driver set the IMU stream timing), re-aligned from now."""
        if period_s <= 0.0 or period_s == task.period_s:
            return
        task.period_s = period_s
        if self._started:
            task.next_s = self._first_deadline(task, self._clock())

    # --- time bases ---------------------------------------------------------------
    def world_time(self, wall_s: float) -> float:
        return self._world0 + (wall_s - self._wall0)

    def _first_deadline(self, task: PeriodicTask, now: float) -> float:
        if task.align_world_s is None:
            return now + task.period_s
        # the first wall instant after now whose world time is align + k * period
        world_now = self.world_time(now)
        k = math.floor((world_now - task.align_world_s) / task.period_s) + 1
        return self._wall0 + (task.align_world_s + k * task.period_s - self._world0)

    # --- lifecycle ----------------------------------------------------------------
    def start(self) -> None:
        if self._started:
            return
        self._wall0 = self._clock()
        self._world0 = float(self.world.now_s()) if self.world is not None else 0.0
        for task in self.tasks:
            task.next_s = self._first_deadline(task, self._wall0)
        self._started = True
        self._runner.start()

    def stop(self) -> None:
        self._runner.stop(2.0)
        self._started = False

    def stats(self) -> dict[str, Any]:
        return {"wakeups": self.wakeups, "max_world_lag_s": self.max_world_lag_s,
                "tasks": {t.name: {"runs": t.runs, "skipped": t.skipped, "late": t.late,
                                   "max_late_s": t.max_late_s, "failures": t.failures}
                          for t in self.tasks}, "late_log": list(self.late_log)}

    # --- the thread ---------------------------------------------------------------
    def _step(self) -> None:
        """One wake-up: sleep in the kernel until the earliest deadline, run what is due."""
        clock = self._clock
        earliest = min(t.next_s for t in self.tasks) if self.tasks else clock() + 0.05
        delay = earliest - clock()
        # the wait is capped so a stop is seen within 0.1 s; an early return just re-waits
        if delay > 0.0 and (self._runner.wait(min(delay, 0.1)) or clock() < earliest):
            return
        self.wakeups += 1
        self._advance_world(earliest)
        now = clock()
        for task in self.tasks:
            if task.next_s <= earliest + BATCH_S:
                self._run_task(task, now)
        world_task = self._world_task
        if world_task is not None:
            # the world has just moved: its own task is only for idle stretches
            world_task.next_s = max(world_task.next_s, earliest + world_task.period_s)

    def _advance_world(self, deadline_s: float) -> None:
        if self.world is None:
            return
        target = self.world_time(deadline_s)
        if target > self.world.now_s():
            self.world.advance(target)
        # how far the world trails the wall clock once it has been stepped
        self.world_lag_s = self.world_time(self._clock()) - float(self.world.now_s())
        self.max_world_lag_s = max(self.max_world_lag_s, self.world_lag_s)

    def _run_task(self, task: PeriodicTask, now: float) -> None:
        late = now - task.next_s
        if late > LATE_S:
            task.late += 1
            if late > 5 * LATE_S:
                self.late_log.append((round(now - self._wall0, 4), task.name, round(late, 4)))
        task.max_late_s = max(task.max_late_s, late)
        try:
            task.fn()
        except Exception as exc:  # one failing device must not stop the others
            task.failures += 1
            if task.failures <= 5:
                log.warning("device clock task %s failed: %s", task.name, exc)
        task.runs += 1
        task.next_s += task.period_s
        behind = math.floor((self._clock() - task.next_s) / task.period_s)
        if behind >= self.max_behind:
            task.skipped += behind
            task.next_s += behind * task.period_s
