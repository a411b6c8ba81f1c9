from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import pytest

from hal.emulators.world import LockedWorld, RealTimeWorld
from tests.hal.world_double import WorldDouble


def wait_until(predicate: Callable[[], bool], timeout_s: float = 3.0, step_s: float = 0.005) -> bool:
    """Poll ``predicate`` until true or timeout (waiting on real I/O, not timing it)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step_s)
    return predicate()


@pytest.fixture
def world() -> Iterator[LockedWorld]:
    locked = LockedWorld(WorldDouble())
    runner = RealTimeWorld(locked)
    runner.start()
    yield locked
    runner.stop()


class ManualClock:
    """A fault plan's clock that the test sets: fault windows open and close when the
    test says, not after a stretch of wall time (the devices still run in real time)."""

    def __init__(self, t_s: float = 0.0) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


def walk_windows(clock: ManualClock, steps: list[tuple[float, str, Callable[[], bool]]],
                 timeout_s: float = 10.0, between: Callable[[], None] | None = None) -> dict[str, bool]:
    """For each (plan time, label, condition): set the plan clock, then wait (generously)
    for the condition; ``between`` runs on every poll (e.g. one control tick)."""
    seen: dict[str, bool] = {}
    for t_s, label, condition in steps:
        clock.t_s = t_s

        def check(cond: Callable[[], bool] = condition) -> bool:
            if between is not None:
                between()
            return cond()

        seen[label] = wait_until(check, timeout_s, step_s=0.002)
    return seen
