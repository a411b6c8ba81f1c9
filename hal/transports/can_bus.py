"""CAN through python-can, one shared bus per (interface, channel).

Several drivers (two Elmo drives, a load cell) share one physical bus and one
adapter; an adapter like slcan can be opened once only. :func:`acquire_bus`
returns a reference-counted :class:`SharedCanBus` with one python-can
``Notifier`` thread that dispatches frames by identifier to subscribers.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable
from typing import Any

import can
from pydantic import Field

from framework.config.base import StrictModel
from hal.transports import TransportError

log = logging.getLogger(__name__)

FrameCallback = Callable[[int, bytes, float], None]


class CanBusConfig(StrictModel):
    """Which python-can interface and channel (``socketcan``/``can0`` on the
    prosthesis computer, ``virtual``/any name in-process, ``slcan_chunked`` (ours)
    or python-can's ``slcan``/a tty path)."""

    interface: str = Field("virtual", description="python-can interface name")
    channel: str = Field("prosthesis-can", min_length=1)
    bitrate: int = Field(1_000_000, gt=0)
    options: dict[str, Any] = Field(default_factory=dict, description="extra python-can arguments")

    def key(self) -> tuple[str, str]:
        return (self.interface, self.channel)


_FORBIDDEN = {"udp_multicast"}  # sends to the machine's real network
#: Our SLCAN bus (:mod:`hal.transports.slcan`): chunked reads, no drain on send.
SLCAN_CHUNKED = "slcan_chunked"


class _Dispatch(can.Listener):
    def __init__(self, owner: SharedCanBus) -> None:
        self._owner = owner

    def on_message_received(self, msg: can.Message) -> None:
        self._owner._dispatch(msg)

    def on_error(self, exc: Exception) -> None:
        self._owner.errors += 1
        log.warning("can %s: receive error: %s", self._owner.config.channel, exc)


class SharedCanBus:
    """One open bus, its notifier and per-identifier subscribers.

    ``notify=False``: no reader thread; whoever owns the transport hands frames
    in with :meth:`deliver` (the SLCAN adapter emulator dispatches in its own
    reader thread, saving a queue and a thread switch per frame).
    """

    def __init__(self, config: CanBusConfig, bus: can.BusABC, notify: bool = True) -> None:
        self.config = config
        self.bus = bus
        self._subs: dict[int, list[FrameCallback]] = {}
        self._listeners: list[can.Listener] = []
        self._lock = threading.Lock()
        self.users = 0
        self.errors = 0
        self.sent = 0
        self.send_errors = 0
        self.notifier = can.Notifier(bus, [_Dispatch(self)], timeout=0.1) if notify else None

    def subscribe(self, can_id: int, callback: FrameCallback) -> None:
        with self._lock:
            self._subs.setdefault(can_id, []).append(callback)

    def unsubscribe(self, can_id: int, callback: FrameCallback) -> None:
        with self._lock:
            callbacks = self._subs.get(can_id, [])
            if callback in callbacks:
                callbacks.remove(callback)

    def add_listener(self, listener: can.Listener) -> None:
        """A listener sees every frame (canopen's ``Network`` listener, for SDO / NMT)."""
        with self._lock:
            self._listeners.append(listener)

    def remove_listener(self, listener: can.Listener) -> None:
        with self._lock, contextlib.suppress(ValueError):
            self._listeners.remove(listener)

    def deliver(self, msg: can.Message) -> None:
        """Dispatch a frame received by the owner of the transport (``notify=False``)."""
        self._dispatch(msg)

    def send(self, can_id: int, data: bytes) -> bool:
        """Send one standard frame; False (counted) when the bus refuses it."""
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            self.sent += 1
            return True
        except can.CanError as exc:
            self.send_errors += 1
            if self.send_errors <= 5:
                log.warning("can %s: send 0x%03X failed: %s", self.config.channel, can_id, exc)
            return False

    def _dispatch(self, msg: can.Message) -> None:
        for listener in tuple(self._listeners):
            try:
                listener.on_message_received(msg)
            except Exception as exc:  # as for subscribers: count, log, carry on
                self.errors += 1
                if self.errors <= 5:
                    log.warning("can %s: listener failed: %s", self.config.channel, exc)
        if msg.is_error_frame or msg.is_remote_frame:
            return
        callbacks = self._subs.get(msg.arbitration_id)
        if not callbacks:
            return
        data = bytes(msg.data)
        for callback in tuple(callbacks):
            try:
                callback(msg.arbitration_id, data, msg.timestamp)
            except Exception as exc:  # one bad subscriber must not starve the others
                self.errors += 1
                if self.errors <= 5:
                    log.warning("can %s: handler for 0x%03X failed: %s", self.config.channel,
                                msg.arbitration_id, exc)

    def close(self) -> None:
        if self.notifier is not None:
            self.notifier.stop(timeout=0.5)
        self.bus.shutdown()


_BUSES: dict[tuple[str, str], SharedCanBus] = {}
_BUSES_LOCK = threading.Lock()


def open_bus(config: CanBusConfig) -> can.BusABC:
    """A new python-can bus (not shared); raises :class:`TransportError`."""
    if config.interface in _FORBIDDEN:
        raise TransportError(f"can: interface '{config.interface}' is not allowed (it uses the real network)")
    kwargs: dict[str, Any] = dict(config.options)
    if config.interface != "virtual":
        kwargs.setdefault("bitrate", config.bitrate)
    try:
        bus: can.BusABC
        if config.interface == SLCAN_CHUNKED:
            from hal.transports.slcan import SlcanBus

            bus = SlcanBus(config.channel, **kwargs)
        else:
            bus = can.Bus(interface=config.interface, channel=config.channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise TransportError(f"can: cannot open {config.interface}:{config.channel}: {exc}") from exc
    return bus


def acquire_bus(config: CanBusConfig) -> SharedCanBus:
    """The shared bus for ``config``'s (interface, channel), opened on first use."""
    with _BUSES_LOCK:
        shared = _BUSES.get(config.key())
        if shared is None:
            shared = SharedCanBus(config, open_bus(config))
            _BUSES[config.key()] = shared
        shared.users += 1
        return shared


def release_bus(shared: SharedCanBus) -> None:
    with _BUSES_LOCK:
        shared.users -= 1
        if shared.users > 0:
            return
        _BUSES.pop(shared.config.key(), None)
    shared.close()
