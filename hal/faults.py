"""Fault injection: one plan, shared by every emulator, scheduled or probabilistic.

A :class:`FaultPlan` holds fault specs (which device, what kind, when, how
likely). Each emulator takes its :meth:`FaultPlan.channel` and asks it, per
outgoing frame, what to do (:class:`FrameAction`), and per tick which device
states are forced (device fault, disconnect / bus-off, stale stream). Every
channel draws from its own RNG seeded from (plan seed, device name), so the
frame-level decisions do not depend on thread interleaving. Window starts and
ends are logged as events that the HAL hands to the record.

Frame kinds: ``loss``, ``corrupt``, ``delay``, ``reorder``, ``duplicate``.
State kinds: ``device_fault`` (EMCY, IMU header failure, insole fault flag),
``disconnect`` (nothing sent; bus-off on CAN), ``stale`` (the device keeps
sending its last sample). Recovery is the end of the window.
"""

from __future__ import annotations

import enum
import heapq
import math
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pydantic import Field, model_validator

from framework.config.base import StrictModel


class FaultKind(enum.StrEnum):
    LOSS = "loss"
    CORRUPT = "corrupt"
    DELAY = "delay"
    REORDER = "reorder"
    DUPLICATE = "duplicate"
    DEVICE_FAULT = "device_fault"
    DISCONNECT = "disconnect"
    STALE = "stale"


FRAME_KINDS = frozenset({FaultKind.LOSS, FaultKind.CORRUPT, FaultKind.DELAY, FaultKind.REORDER,
                         FaultKind.DUPLICATE})
STATE_KINDS = frozenset({FaultKind.DEVICE_FAULT, FaultKind.DISCONNECT, FaultKind.STALE})


class FaultSpec(StrictModel):
    """One fault: on ``device`` (or ``*``), from ``start_s`` for ``duration_s``
    (plan clock, seconds since the emulators started; no start = whole run),
    each frame hit with ``probability`` (frame kinds)."""

    device: str = Field(min_length=1, description="emulated device name, or '*' for all")
    kind: FaultKind
    start_s: float | None = Field(None, ge=0.0)
    duration_s: float = Field(math.inf, gt=0.0, allow_inf_nan=True, description="inf: until the run ends")
    probability: float = Field(1.0, ge=0.0, le=1.0)
    delay_s: float = Field(0.01, ge=0.0, le=1.0, description="for kind 'delay'")

    @model_validator(mode="after")
    def _state_faults_are_scheduled(self) -> FaultSpec:
        if self.kind in STATE_KINDS and self.start_s is None:
            raise ValueError(f"fault '{self.kind.value}' on '{self.device}' needs start_s (a window)")
        return self

    def active(self, t_s: float) -> bool:
        if self.start_s is None:
            return True
        return self.start_s <= t_s < self.start_s + self.duration_s


class FaultPlanConfig(StrictModel):
    seed: int = 0
    faults: list[FaultSpec] = Field(default_factory=list)


@dataclass(frozen=True, slots=True)
class FrameAction:
    drop: bool = False
    corrupt: bool = False
    duplicate: bool = False
    reorder: bool = False
    delay_s: float = 0.0


PASS = FrameAction()


@dataclass
class FaultCounters:
    injected: dict[str, int] = field(default_factory=dict)

    def bump(self, kind: FaultKind) -> None:
        self.injected[kind.value] = self.injected.get(kind.value, 0) + 1


class FaultChannel:
    """The plan as one device sees it."""

    def __init__(self, plan: FaultPlan, device: str) -> None:
        self.plan = plan
        self.device = device
        self.specs = [s for s in plan.config.faults if s.device in (device, "*")]
        self._frame_specs = [s for s in self.specs if s.kind in FRAME_KINDS]
        self._state_specs = [s for s in self.specs if s.kind in STATE_KINDS]
        seed = zlib.crc32(device.encode()) ^ plan.config.seed
        self.rng = np.random.default_rng(seed)
        self.counters = FaultCounters()
        self._in_state: set[FaultKind] = set()

    def now_s(self) -> float:
        return self.plan.now_s()

    def frame_action(self, t_s: float | None = None) -> FrameAction:
        """What to do with the next outgoing frame."""
        if not self._frame_specs:
            return PASS
        t = self.now_s() if t_s is None else t_s
        flags: dict[str, object] = {}
        for spec in self._frame_specs:
            if not spec.active(t) or self.rng.random() >= spec.probability:
                continue
            self.counters.bump(spec.kind)
            if spec.kind is FaultKind.LOSS:
                flags["drop"] = True
            elif spec.kind is FaultKind.CORRUPT:
                flags["corrupt"] = True
            elif spec.kind is FaultKind.DUPLICATE:
                flags["duplicate"] = True
            elif spec.kind is FaultKind.REORDER:
                flags["reorder"] = True
            elif spec.kind is FaultKind.DELAY:
                flags["delay_s"] = spec.delay_s
        return FrameAction(**flags) if flags else PASS  # type: ignore[arg-type]

    def states(self, t_s: float | None = None) -> frozenset[FaultKind]:
        """State faults active now; window edges are logged as plan events."""
        if not self._state_specs:
            return frozenset()
        t = self.now_s() if t_s is None else t_s
        active = {s.kind for s in self._state_specs if s.active(t)}
        for kind in active - self._in_state:
            self.counters.bump(kind)
            self.plan.log_event("fault_start", f"{self.device}: {kind.value}")
        for kind in self._in_state - active:
            self.plan.log_event("fault_end", f"{self.device}: {kind.value} recovered")
        self._in_state = active
        return frozenset(active)

    def corrupt(self, data: bytes) -> bytes:
        """Flip one random bit (serial, UDP: the checksum must catch it)."""
        if not data:
            return data
        raw = bytearray(data)
        index = int(self.rng.integers(len(raw)))
        raw[index] ^= 1 << int(self.rng.integers(8))
        return bytes(raw)


class FaultPlan:
    """The shared plan: a clock, channels per device and an event log."""

    def __init__(self, config: FaultPlanConfig | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config or FaultPlanConfig()
        self._clock = clock
        self._t0 = clock()
        self._events: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self._channels: dict[str, FaultChannel] = {}

    def restart_clock(self) -> None:
        self._t0 = self._clock()

    def now_s(self) -> float:
        return self._clock() - self._t0

    def channel(self, device: str) -> FaultChannel:
        with self._lock:
            if device not in self._channels:
                self._channels[device] = FaultChannel(self, device)
            return self._channels[device]

    def log_event(self, kind: str, text: str) -> None:
        with self._lock:
            self._events.append((kind, text))

    def drain_events(self) -> list[tuple[str, str]]:
        with self._lock:
            events, self._events = self._events, []
        return events

    def injected(self) -> dict[str, dict[str, int]]:
        return {name: dict(ch.counters.injected) for name, ch in self._channels.items()}


class FaultyLink:
    """Applies frame actions between an emulator and its transport.

    ``send(item)`` decides the action and either sends now, later (delay; sent
    by :meth:`flush`, which the emulator calls every tick), after the next
    frame (reorder), twice (duplicate), corrupted, or not at all.
    """

    def __init__(self, channel: FaultChannel, transmit: Callable[[bytes], None],
                 corrupt: Callable[[bytes], bytes] | None = None) -> None:
        self.channel = channel
        self._transmit = transmit
        self._corrupt = corrupt or channel.corrupt
        self._held: bytes | None = None
        self._delayed: list[tuple[float, int, bytes]] = []
        self._n = 0
        self.sent = 0
        #: Called with each frame actually emitted (benchmarks time the send here).
        self.observer: Callable[[bytes], None] | None = None

    def send(self, data: bytes) -> None:
        action = self.channel.frame_action()
        if action.drop:
            return
        if action.corrupt:
            data = self._corrupt(data)
        if action.delay_s > 0.0:
            self._n += 1
            heapq.heappush(self._delayed, (self.channel.now_s() + action.delay_s, self._n, data))
            return
        if action.reorder and self._held is None:
            self._held = data
            return
        self._emit(data)
        if action.duplicate:
            self._emit(data)
        if self._held is not None:
            held, self._held = self._held, None
            self._emit(held)

    def flush(self) -> None:
        now = self.channel.now_s()
        while self._delayed and self._delayed[0][0] <= now:
            self._emit(heapq.heappop(self._delayed)[2])

    def _emit(self, data: bytes) -> None:
        if self.observer is not None:
            self.observer(data)
        self._transmit(data)
        self.sent += 1
