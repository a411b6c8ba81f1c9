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
