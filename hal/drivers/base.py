"""What every driver shares: config base, build context, stream statistics,
clock mapping and health."""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

from pydantic import Field, ValidationError

from framework.config.base import StrictModel
from framework.config.device import DeviceSpec
from framework.signals import DeviceHealth, Health

Clock = Callable[[], float]


class DriverConfigError(ValueError):
    """A driver's ``params`` do not validate (names the device and the fields)."""


class DriverConfig(StrictModel):
    stale_after_s: float | None = Field(
        None, gt=0.0, description="age beyond which samples are stale (default: hal.stale_after_s)")


@dataclass(frozen=True)
class DeviceContext:
    """What the HAL builder hands every driver: the device file, the loop's
    clock (samples are stamped on it) and the default staleness limit."""

    device: DeviceSpec | None = None
    clock: Clock = time.monotonic
    stale_after_s: float = 0.02
    extras: dict[str, Any] = field(default_factory=dict)


class DriverMixin:
    """``from_config`` for every driver class that declares ``Config``."""

    Config: ClassVar[type[DriverConfig]] = DriverConfig

    @classmethod
    def parse_config(cls, name: str, params: dict[str, Any]) -> DriverConfig:
        try:
            return cls.Config.model_validate(params)
        except ValidationError as exc:
            raise DriverConfigError(f"device '{name}' ({cls.__name__}): {exc}") from exc

    @classmethod
    def from_config(cls, name: str, params: dict[str, Any], context: DeviceContext) -> Any:
        config = cls.parse_config(name, params)
        return cls(name, config, context)  # type: ignore[call-arg]


class StreamStats:
    """Counters and rate of one incoming stream (updated by the receiver thread)."""

    def __init__(self, clock: Clock) -> None:
        self._clock = clock
        self.received = 0
        self.lost = 0
        self.errors = 0
        self.dropped = 0  # late or duplicate frames
        self.last_rx_s = -math.inf
        self.last_sample_s = -math.inf
        self._rate_mark_s = clock()
        self._rate_mark_n = 0
        self._rate_hz = 0.0

    def on_sample(self, t_rx_s: float, t_sample_s: float) -> None:
        self.received += 1
        self.last_rx_s = t_rx_s
        self.last_sample_s = t_sample_s

    def rate_hz(self, now_s: float) -> float:
        """Receive rate over the last >= 0.5 s window."""
        span = now_s - self._rate_mark_s
        if span < 0.0:  # the loop clock was re-based: restart the window
            self._rate_mark_s, self._rate_mark_n = now_s, self.received
        elif span >= 0.5:
            self._rate_hz = (self.received - self._rate_mark_n) / span
            self._rate_mark_s, self._rate_mark_n = now_s, self.received
        return self._rate_hz

    def health(self, name: str, now_s: float, stale_after_s: float, fault: str = "",
               extra_errors: int = 0) -> DeviceHealth:
        age = now_s - self.last_sample_s
        rate = self.rate_hz(now_s)
        if fault:
            status, reason = Health.FAULT, fault
        elif self.received == 0:
            status, reason = Health.STALE, "no sample yet"
        elif age > stale_after_s:
            status, reason = Health.STALE, f"last sample {age * 1e3:.1f} ms old"
        else:
            status, reason = Health.OK, ""
        age_out = age if math.isfinite(age) else math.inf
        return DeviceHealth(name, status, rate, age_out, self.received, self.lost,
                            self.errors + self.dropped + extra_errors, reason)


class WindowMin:
    """Minimum over the last ``window`` values (monotonic deque, O(1) amortised)."""

    def __init__(self, window: int) -> None:
        self.window = window
        self._q: deque[tuple[int, float]] = deque()
        self._n = 0

    def push(self, value: float) -> float:
        q = self._q
        while q and q[-1][1] >= value:
            q.pop()
        q.append((self._n, value))
        if q[0][0] <= self._n - self.window:
            q.popleft()
        self._n += 1
        return q[0][1]

    @property
    def value(self) -> float:
        return self._q[0][1] if self._q else math.nan


class ClockMapper:
    """Maps a remote clock onto the local one with a minimum filter.

    ``local - remote`` is offset + transport delay; its running minimum over a
    window tracks offset + minimum delay (slow drift included), so
    ``to_local(t_remote)`` is the remote time on the local clock up to the
    minimum delay.
    """

    def __init__(self, window: int = 1000) -> None:
        self._min = WindowMin(window)

    def update(self, t_remote_s: float, t_local_s: float) -> None:
        self._min.push(t_local_s - t_remote_s)

    def to_local(self, t_remote_s: float) -> float:
        return t_remote_s + self._min.value

    @property
    def offset_s(self) -> float:
        return self._min.value
