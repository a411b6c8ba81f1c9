"""Services the loop steps beside the hardware: the contract, not the simulator.

A *service* is anything that runs next to the devices for one run and that
the loop drives once per tick after writing the commands: the simulated world
(lockstep: it advances exactly one control period per tick), the process that
hosts the device emulators (real time: stepping is a no-op), or a
motion-capture bridge on a bench. The loop knows only this contract; which
services exist is decided by the HAL mode that opened the devices
(``hal.open(config, services)``), so ``framework/`` never imports
``hal.sim``.

A service may

- publish a :class:`TruthSample` (a reference measurement of the real state,
  e.g. the simulator's plant, or motion capture): recorded and shown as a
  separate, labelled overlay, never fed to a controller;
- raise :class:`ServiceEvent` records (written to the event ring with the
  service's name as source);
- ask the loop to stop with a :class:`StopRequest` (a simulated fall, an
  emulator process that died): the loop ends the run in the same tick, with
  the drives disabled and the summary written.
"""

from __future__ import annotations

import contextlib
import logging
import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from framework.signals import FloatArray

log = logging.getLogger(__name__)


def _nan(n: int) -> FloatArray:
    return np.full(n, math.nan)


@dataclass(frozen=True, slots=True)
class TruthSample:
    """The true state of the plant at ``t_s`` (loop clock), as far as a source knows it.

    Orders as the tick record: ``q`` / ``qd`` as (base x m, base z m, pitch rad,
    knee rad, ankle rad); planar wrenches as (fx N, fz N, my N m). NaN where the
    source does not measure a quantity.
    """

    t_s: float
    q: FloatArray = field(default_factory=lambda: _nan(5))
    qd: FloatArray = field(default_factory=lambda: _nan(5))
    ground_wrench: FloatArray = field(default_factory=lambda: _nan(3))
    socket_wrench: FloatArray = field(default_factory=lambda: _nan(3))
    cop_x_m: float = math.nan


@dataclass(frozen=True, slots=True)
class ServiceEvent:
    """Something a service wants in the record (``kind`` <= 32 bytes, ``detail`` <= 192)."""

    kind: str
    detail: str


@dataclass(frozen=True, slots=True)
class StopRequest:
    """Ask the loop to end the run. ``kind`` is a category a reader can count
    (``"fall"``, ``"service_lost"``, ...); ``reason`` says what happened."""

    kind: str
    reason: str
    source: str


@runtime_checkable
class Service(Protocol):
    """What the loop drives. All methods are called from the loop's thread."""

    name: str

    def start(self) -> None:
        """Before the first tick. Idempotent."""

    def stop(self) -> None:
        """After the last tick. Idempotent, never raises."""

    def step(self, t_next_s: float) -> None:
        """Bring the service to loop time ``t_next_s`` (a no-op for real-time services)."""

    def truth(self) -> TruthSample | None:
        """The newest truth sample, or None when the service has none."""

    def drain_events(self) -> list[ServiceEvent]:
        """Events since the last call."""

    def drain_stop_requests(self) -> list[StopRequest]:
        """Stop requests since the last call."""


class ServiceBase:
    """The generic work of a service, as python-can's ``BusABC`` does for buses: event
    and stop-request queues, and no-op lifecycle hooks. A service overrides what it
    does (usually ``step``, and ``truth`` if it has one) and calls :meth:`emit` and
    :meth:`request_stop`."""

    name = "service"

    def __init__(self) -> None:
        self._events: list[ServiceEvent] = []
        self._stops: list[StopRequest] = []

    def start(self) -> None:
        """Before the first tick. Idempotent."""

    def stop(self) -> None:
        """After the last tick. Idempotent, never raises."""

    def step(self, t_next_s: float) -> None:
        """Bring the service to loop time ``t_next_s``."""

    def truth(self) -> TruthSample | None:
        return None

    def emit(self, kind: str, detail: str) -> None:
        self._events.append(ServiceEvent(kind, detail))

    def request_stop(self, kind: str, reason: str) -> None:
        self._stops.append(StopRequest(kind, reason, self.name))

    def drain_events(self) -> list[ServiceEvent]:
        events, self._events = self._events, []
        return events

    def drain_stop_requests(self) -> list[StopRequest]:
        stops, self._stops = self._stops, []
        return stops


class ServiceSet:
    """The services of one run, in the order they were added (keyed by name,
    so teardown is one call and the record names its sources)."""

    def __init__(self) -> None:
        self._services: dict[str, Service] = {}

    def add(self, service: Service) -> None:
        if service.name in self._services:
            raise ValueError(f"service '{service.name}' is added twice")
        self._services[service.name] = service

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter(self._services.values())

    def __len__(self) -> int:
        return len(self._services)

    def __contains__(self, name: object) -> bool:
        return name in self._services

    def get(self, name: str) -> Service | None:
        return self._services.get(name)

    @property
    def names(self) -> list[str]:
        return list(self._services)

    def start(self) -> None:
        started: list[Service] = []
        try:
            for service in self._services.values():
                service.start()
                started.append(service)
        except Exception:
            for service in reversed(started):
                with contextlib.suppress(Exception):
                    service.stop()
            raise

    def stop(self) -> None:
        for service in reversed(list(self._services.values())):
            try:
                service.stop()
            except Exception as exc:  # stopping must reach every service
                log.warning("service %s: stop failed: %s", service.name, exc)

    def step(self, t_next_s: float) -> None:
        for service in self._services.values():
            service.step(t_next_s)

    def truth(self) -> tuple[str, TruthSample] | None:
        """The first service's truth that has one: (source name, sample)."""
        for service in self._services.values():
            sample = service.truth()
            if sample is not None:
                return service.name, sample
        return None

    def drain(self) -> tuple[list[tuple[str, ServiceEvent]], list[StopRequest]]:
        events: list[tuple[str, ServiceEvent]] = []
        stops: list[StopRequest] = []
        for service in self._services.values():
            events += [(service.name, ev) for ev in service.drain_events()]
            stops += service.drain_stop_requests()
        return events, stops
