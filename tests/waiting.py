"""Waiting on conditions, never on sleeps: poll a predicate up to a generous deadline.

The deadline is far above the time the condition normally takes (it bounds a hang, it
does not measure speed), so a loaded machine makes a test slower, never red.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

#: Default deadline: a condition that normally holds within milliseconds gets 30 s.
DEFAULT_TIMEOUT_S = 30.0


def wait_until(predicate: Callable[[], T | None], timeout_s: float = DEFAULT_TIMEOUT_S,
               period_s: float = 0.02, what: str = "condition") -> T:
    """Poll until ``predicate()`` is truthy and return that value; TimeoutError naming
    ``what`` after ``timeout_s``. The predicate runs once more at the deadline, so a
    process descheduled across the whole wait still gets its answer."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            value = predicate()
            if value:
                return value
            raise TimeoutError(f"{what} not met within {timeout_s} s")
        time.sleep(period_s)
