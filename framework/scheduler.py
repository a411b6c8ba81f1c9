"""Fixed-rate scheduler on absolute deadlines.

Real-time mode sleeps until shortly before each deadline, then spins the short
rest (never the whole period), so a 2-core machine stays usable and lateness
stays in the tens of microseconds. Lockstep mode runs ticks back to back on a
simulated clock (deterministic, faster than real time).
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from framework.config.models import RealtimeSettings

log = logging.getLogger(__name__)

#: Timing samples kept for the summary (a ring of the most recent ticks).
TIMING_HISTORY = 1 << 20


class StopLoop(Exception):
    """Raised by the overrun policy 'stop'."""


@dataclass
class TimingStats:
    """Per-tick lateness and stage durations, in microseconds, preallocated."""

    n_stages: int
    capacity: int = TIMING_HISTORY
    count: int = 0
    overruns: int = 0
    lateness_us: np.ndarray = field(init=False)
    stages_us: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.lateness_us = np.zeros(self.capacity, dtype=np.float64)
        self.stages_us = np.zeros((self.capacity, self.n_stages), dtype=np.float64)

    def record(self, lateness_us: float) -> int:
        index = self.count % self.capacity
        self.lateness_us[index] = lateness_us
        self.count += 1
        return index

    def valid(self) -> slice:
        return slice(0, min(self.count, self.capacity))

    @staticmethod
    def percentiles(values: np.ndarray) -> dict[str, float]:
        if values.size == 0:
            return {"p50": 0.0, "p99": 0.0, "p99.9": 0.0, "max": 0.0}
        p50, p99, p999 = np.percentile(values, [50, 99, 99.9])
        return {"p50": float(p50), "p99": float(p99), "p99.9": float(p999), "max": float(values.max())}


@dataclass(frozen=True, slots=True)
class RealtimeReport:
    applied: tuple[str, ...]
    not_applied: tuple[str, ...]


def apply_realtime_settings(settings: RealtimeSettings) -> RealtimeReport:
    """Apply what is permitted; report what was not (never raises)."""
    applied: list[str] = []
    refused: list[str] = []
    if settings.cpu_affinity:
        try:
            os.sched_setaffinity(0, settings.cpu_affinity)
            applied.append(f"cpu_affinity={settings.cpu_affinity}")
        except (OSError, AttributeError) as exc:
            refused.append(f"cpu_affinity: {exc}")
    if settings.priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(settings.priority))
            applied.append(f"SCHED_FIFO priority {settings.priority}")
        except (OSError, AttributeError) as exc:
            refused.append(f"SCHED_FIFO priority {settings.priority}: {exc}")
    if settings.mlockall:
        try:
            import ctypes

            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            mcl_current, mcl_future = 1, 2
            if libc.mlockall(mcl_current | mcl_future) != 0:
                raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
            applied.append("mlockall")
        except OSError as exc:
            refused.append(f"mlockall: {exc}")
    if settings.gc_freeze:
        gc.collect()
        gc.freeze()
        applied.append("gc.freeze")
    for line in refused:
        log.warning("real-time setting not applied: %s", line)
    return RealtimeReport(tuple(applied), tuple(refused))


@dataclass(frozen=True, slots=True)
class RealtimeState:
    policy: int | None
    param: int | None
    affinity: frozenset[int] | None


def save_realtime_state() -> RealtimeState:
    """What :func:`apply_realtime_settings` may change, to undo it after a run."""
    try:
        policy: int | None = os.sched_getscheduler(0)
        param: int | None = os.sched_getparam(0).sched_priority
    except (OSError, AttributeError):
        policy = param = None
    try:
        affinity: frozenset[int] | None = frozenset(os.sched_getaffinity(0))
    except (OSError, AttributeError):
        affinity = None
    return RealtimeState(policy, param, affinity)


def restore_realtime_state(state: RealtimeState) -> None:
    """Undo scheduling policy, affinity and gc.freeze (never raises). mlockall stays."""
    if state.policy is not None and state.param is not None:
        with contextlib.suppress(OSError, AttributeError):
            if os.sched_getscheduler(0) != state.policy or os.sched_getparam(0).sched_priority != state.param:
                os.sched_setscheduler(0, state.policy, os.sched_param(state.param))
    if state.affinity is not None:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setaffinity(0, state.affinity)
    gc.unfreeze()


TickFn = Callable[[int, float, float], bool]
"""tick(index, t_loop_s, lateness_us) -> keep running?"""


class Scheduler:
    """Calls ``tick`` at ``rate_hz``; ``t_loop_s = index / rate_hz`` in both modes."""

    def __init__(self, rate_hz: float, realtime: bool, spin_us: float = 150.0,
                 overrun_policy: Literal["count", "skip", "stop"] = "count",
                 max_consecutive_overruns: int = 50, n_stages: int = 6) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be positive")
        self.rate_hz = rate_hz
        self.period_s = 1.0 / rate_hz
        self.realtime = realtime
        self.spin_s = spin_us * 1e-6
        self.overrun_policy = overrun_policy
        self.max_consecutive_overruns = max_consecutive_overruns
        self.stats = TimingStats(n_stages)
        self.skipped = 0
        self.wall_elapsed_s = 0.0
        self._stop = False

    def request_stop(self) -> None:
        self._stop = True

    def run(self, tick: TickFn, max_ticks: int | None = None) -> int:
        """Run until ``tick`` returns False, ``request_stop`` or ``max_ticks``; returns ticks run."""
        start_wall = time.perf_counter()
        try:
            if self.realtime:
                return self._run_realtime(tick, max_ticks)
            return self._run_lockstep(tick, max_ticks)
        finally:
            self.wall_elapsed_s = time.perf_counter() - start_wall

    def _run_lockstep(self, tick: TickFn, max_ticks: int | None) -> int:
        index = 0
        while not self._stop and (max_ticks is None or index < max_ticks):
            if not tick(index, index * self.period_s, 0.0):
                index += 1
                break
            index += 1
        return index

    def _run_realtime(self, tick: TickFn, max_ticks: int | None) -> int:
        clock = time.perf_counter
        period = self.period_s
        spin = self.spin_s
        start = clock() + period  # first deadline one period out, after set-up settles
        index = ran = consecutive = 0
        while not self._stop and (max_ticks is None or ran < max_ticks):
            deadline = start + index * period
            remaining = deadline - clock()
            if remaining > spin:
                time.sleep(remaining - spin)
            while clock() < deadline:
                pass
            lateness_us = (clock() - deadline) * 1e6
            keep = tick(index, index * period, lateness_us)
            ran += 1
            if not keep:
                break
            finished = clock()
            index += 1
            if finished > start + index * period:
                self.stats.overruns += 1
                consecutive += 1
                if self.overrun_policy == "skip":
                    missed = int((finished - start) / period) - index + 1
                    self.skipped += missed
                    index += missed
                elif self.overrun_policy == "stop" and consecutive >= self.max_consecutive_overruns:
                    raise StopLoop(f"{consecutive} consecutive overruns at {self.rate_hz:g} Hz")
            else:
                consecutive = 0
        return ran
