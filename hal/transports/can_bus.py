"""CAN through python-can, one shared bus per (interface, channel).

Several drivers (two Elmo drives, a load cell) share one physical bus and one
adapter; an adapter like slcan can be opened once only. :func:`acquire_bus`
returns a reference-counted :class:`SharedCanBus` that dispatches frames by
identifier to subscribers: from a python-can ``Notifier`` thread during
start-up (canopen's SDO client blocks waiting for answers), and from the loop's
thread once :meth:`SharedCanBus.stop_notifier` has ended that thread
(:meth:`SharedCanBus.poll`, non-blocking and bounded per tick).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Container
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
    max_frames_per_poll: int = Field(32, ge=1, le=4096, description=(
        "frames dispatched per loop tick at most; the rest wait for the next tick (a burst "
        "cannot stretch a tick). A tick of the emulated rig carries 4 (drives) or 3 (load cell)"))

    def key(self) -> tuple[str, str]:
        return (self.interface, self.channel)


_FORBIDDEN = {"udp_multicast"}  # sends to the machine's real network
#: Our SLCAN bus (:mod:`hal.transports.slcan`): chunked reads, no drain on send.
SLCAN_CHUNKED = "slcan_chunked"


class _Dispatch(can.Listener):
    def __init__(self, owner: SharedCanBus) -> None:
        self._owner = owner

    def on_message_received(self, msg: can.Message) -> None:
        self._owner.deliver(msg)

    def on_error(self, exc: Exception) -> None:
        self._owner.errors += 1
        log.warning("can %s: receive error: %s", self._owner.config.channel, exc)


class SharedCanBus:
    """One open bus, its subscribers, and who receives: a notifier thread or the loop.

    ``notify=True``: a python-can ``Notifier`` thread dispatches frames as they arrive
    (start-up, and the emulators' side). :meth:`stop_notifier` ends it; from then on
    :meth:`poll` drains the bus in the caller's thread without blocking, at most
    ``config.max_frames_per_poll`` frames per tick. On our SLCAN bus the frames are
    decoded straight to ``(id, data)`` (:meth:`hal.transports.slcan.SlcanBus.recv_frames`);
    other python-can buses are read with ``recv(timeout=0)``.

    ``notify=False``: no reader thread; whoever owns the transport hands frames
    in with :meth:`deliver` / :meth:`deliver_frame` (the SLCAN adapter emulator
    dispatches in its own reader thread, saving a queue and a thread switch per frame).

    Subscribers and listeners are ``callback(can_id, data, timestamp)``; a listener
    sees every data frame (canopen's ``Network.notify``, for SDO / NMT / EMCY), a
    subscriber the standard frames of its identifier.
    """

    def __init__(self, config: CanBusConfig, bus: can.BusABC, notify: bool = True) -> None:
        self.config = config
        self.bus = bus
        self._subs: dict[int, list[FrameCallback]] = {}
        self._listeners: list[tuple[FrameCallback, Container[int] | None]] = []
        self._lock = threading.Lock()
        self.users = 0
        self.errors = 0
        self.sent = 0
        self.send_errors = 0
        #: polls that stopped at the bound with frames left for the next tick
        self.deferred_polls = 0
        self.polled_frames = 0
        self._last_poll_s: float | None = None
        #: While :meth:`poll` dispatches: the tick's time it was called with (subscribers
        #: stamp receptions with it, the loop's snapshot time); None otherwise.
        self.rx_time_s: float | None = None
        recv_frames = getattr(bus, "recv_frames", None)
        self._recv_frames: Callable[[int], list[tuple[int, bytes, float]]] | None = (
            recv_frames if callable(recv_frames) else None)
        send_frame = getattr(bus, "send_frame", None)
        self._send_frame: Callable[[int, bytes, bool], None] | None = (
            send_frame if callable(send_frame) else None)
        self.notifier = can.Notifier(bus, [_Dispatch(self)], timeout=0.1) if notify else None

    @property
    def polled(self) -> bool:
        """True once frames are received in :meth:`poll` (no notifier thread)."""
        return self.notifier is None

    def stop_notifier(self) -> None:
        """End the notifier thread (joined); :meth:`poll` receives from now on. Idempotent."""
        notifier, self.notifier = self.notifier, None
        if notifier is not None:
            notifier.stop(timeout=1.0)

    # Copy-on-write: dispatch iterates the current list without copying it per frame.
    def subscribe(self, can_id: int, callback: FrameCallback) -> None:
        with self._lock:
            self._subs[can_id] = [*self._subs.get(can_id, ()), callback]

    def unsubscribe(self, can_id: int, callback: FrameCallback) -> None:
        with self._lock:
            callbacks = self._subs.get(can_id, [])
            if callback in callbacks:
                remaining = list(callbacks)
                remaining.remove(callback)
                self._subs[can_id] = remaining

    def add_listener(self, listener: FrameCallback, ids: Container[int] | None = None) -> None:
        """A listener sees every data frame, or those whose identifier is in ``ids`` (a
        live container: canopen's ``Network.subscribers``, so frames nobody in canopen
        listens to cost no call)."""
        with self._lock:
            self._listeners = [*self._listeners, (listener, ids)]

    def remove_listener(self, listener: FrameCallback) -> None:
        with self._lock:
            self._listeners = [x for x in self._listeners if x[0] != listener]

    def deliver(self, msg: can.Message) -> None:
        """Dispatch a python-can message (notifier thread, or the owner of the transport)."""
        if msg.is_error_frame or msg.is_remote_frame:
            return  # no subscriber or listener takes them (canopen ignores them too)
        self._dispatch(msg.arbitration_id, bytes(msg.data), msg.timestamp, msg.is_extended_id)

    def deliver_frame(self, can_id: int, data: bytes, timestamp: float) -> None:
        """Dispatch a standard data frame handed in by the owner of the transport."""
        self._dispatch(can_id, data, timestamp)

    def poll(self, now_s: float | None = None) -> int:
        """Drain what has arrived, without blocking, in the caller's thread: at most
        ``max_frames_per_poll`` frames (the rest stay queued for the next call). Once per
        ``now_s`` (several drivers share a bus and each polls it in a tick); a no-op while
        the notifier thread runs. Returns the frames dispatched."""
        if self.notifier is not None:
            return 0
        if now_s is not None:
            if now_s == self._last_poll_s:
                return 0
            self._last_poll_s = now_s
        limit = self.config.max_frames_per_poll
        n = 0
        self.rx_time_s = now_s
        try:
            if self._recv_frames is not None:
                frames = self._recv_frames(limit)
                if frames:
                    self._dispatch_all(frames)
                n = len(frames)
                left = bool(getattr(self.bus, "rx_backlog", 0))
            else:
                recv = self.bus.recv
                msg = None
                while n < limit:
                    msg = recv(0.0)
                    if msg is None:
                        break
                    self.deliver(msg)
                    n += 1
                left = msg is not None  # stopped at the bound: maybe more queued
        except (can.CanError, OSError) as exc:
            self.errors += 1
            left = False
            if self.errors <= 5:
                log.warning("can %s: receive error: %s", self.config.channel, exc)
        finally:
            self.rx_time_s = None
        self.deferred_polls += left
        self.polled_frames += n
        return n

    def send(self, can_id: int, data: bytes, flush: bool = True) -> bool:
        """Send one standard frame; False (counted) when the bus refuses it.

        ``flush=False``: the bus may hold the frame and write it with the next flushing
        send (our SLCAN bus: one write for a tick's RPDOs, heartbeat and SYNC, in order;
        held frames also go out on the next receive). Other buses send at once."""
        try:
            if self._send_frame is not None:
                self._send_frame(can_id, data, flush)
            else:
                self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            self.sent += 1
            return True
        except can.CanError as exc:
            self.send_errors += 1
            if self.send_errors <= 5:
                log.warning("can %s: send 0x%03X failed: %s", self.config.channel, can_id, exc)
            return False

    def _dispatch_all(self, frames: list[tuple[int, bytes, float]]) -> None:
        """:meth:`_dispatch` for a tick's standard frames, the loop inline (the loop's
        thread: one Python call per frame less)."""
        listeners, subs = self._listeners, self._subs
        for can_id, data, timestamp in frames:
            for listener, ids in listeners:
                if ids is not None and can_id not in ids:
                    continue
                try:
                    listener(can_id, data, timestamp)
                except Exception as exc:  # as in _dispatch
                    self.errors += 1
                    if self.errors <= 5:
                        log.warning("can %s: listener failed: %s", self.config.channel, exc)
            callbacks = subs.get(can_id)
            if not callbacks:
                continue
            for callback in callbacks:
                try:
                    callback(can_id, data, timestamp)
                except Exception as exc:  # as in _dispatch
                    self.errors += 1
                    if self.errors <= 5:
                        log.warning("can %s: handler for 0x%03X failed: %s", self.config.channel,
                                    can_id, exc)

    def _dispatch(self, can_id: int, data: bytes, timestamp: float, extended: bool = False) -> None:
        for listener, ids in self._listeners:
            if ids is not None and can_id not in ids:
                continue
            try:
                listener(can_id, data, timestamp)
            except Exception as exc:  # as for subscribers: count, log, carry on
                self.errors += 1
                if self.errors <= 5:
                    log.warning("can %s: listener failed: %s", self.config.channel, exc)
        if extended:
            return  # subscriptions are 11-bit identifiers
        callbacks = self._subs.get(can_id)
        if not callbacks:
            return
        for callback in callbacks:
            try:
                callback(can_id, data, timestamp)
            except Exception as exc:  # one bad subscriber must not starve the others
                self.errors += 1
                if self.errors <= 5:
                    log.warning("can %s: handler for 0x%03X failed: %s", self.config.channel,
                                can_id, exc)

    def close(self) -> None:
        self.stop_notifier()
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
