"""An SLCAN adapter as a python-can bus that reads in chunks and never drains.

python-can's own ``slcan`` interface reads the port one byte per call and
``tcdrain``s the port after every frame it sends; over a pseudo-terminal the
drain waits for the other process to read, so the control loop's write blocked
on the emulator process. :class:`SlcanBus` keeps the port non-blocking:
``send`` is one ``os.write`` (a partial write is kept and completed by the next
send or receive, so a line is never split between frames), and the receive
path blocks in ``select`` and reads everything available at once, parsed by
:class:`hal.codecs.slcan.SlcanStreamParser`. The control loop receives without
python-can: :meth:`SlcanBus.recv_frames` reads what the port has (one
non-blocking read) and decodes standard data frames straight to ``(id, data)``.

Use it with ``CanBusConfig(interface="slcan_chunked", channel="/dev/ttyACM0")``
(:func:`hal.transports.can_bus.open_bus`); ``channel="socket://host:port"``
speaks the same protocol over TCP (an SLCAN adapter behind a network bridge,
and the emulated mode: see :mod:`hal.transports.stream_link`); ``channel="unix://<path>"``
over a Unix-domain stream socket (the emulated mode's adapters).
"""

from __future__ import annotations

import binascii
import contextlib
import logging
import os
import re
import select
import socket
import termios
import threading
import time
import tty
from collections import deque
from typing import Any

import can
import numpy as np

from hal.codecs import CodecError
from hal.codecs import slcan as codec
from hal.transports import TransportError
from hal.transports.stream_link import (
    SOCKET_PREFIX,
    UNIX_PREFIX,
    parse_socket_url,
    parse_unix_url,
    unix_stream_socket,
)

_scan: Any
try:  # numba is a dependency; without it the regular expression decodes (same results)
    from hal.transports._slcan_kernel import scan as _scan
except ImportError:  # pragma: no cover - numba missing
    _scan = None
#: Bytes per frame record of the scanner's output (hal.transports._slcan_kernel.RECORD).
_RECORD = 11

log = logging.getLogger(__name__)
#: Unsent bytes kept when the port is full; beyond this the frame is refused.
MAX_PENDING = 4096
_ERROR_BACKOFF_S = 0.01


#: A standard data frame line (the hot path; the DLC is checked against the data length).
_STANDARD = re.compile(rb"t([0-7][0-9A-Fa-f]{2})([0-8])((?:[0-9A-Fa-f]{2}){0,8})")


class SlcanParser(codec.SlcanStreamParser):
    """The stream parser with a receive path for the control loop (:meth:`feed_standard`)."""

    def __init__(self) -> None:
        super().__init__()
        self.ignored = 0  # remote / extended frames skipped by feed_standard
        # the scanner's output buffers, sized for the largest chunk seen (a read is 4096 B)
        self._capacity = 0
        self._out = np.zeros(0, dtype=np.uint8)
        self._spans = np.zeros(0, dtype=np.int64)
        self._grow(4096 + codec.MAX_LINE)

    def feed_standard(self, chunk: bytes) -> list[tuple[int, bytes]]:
        """As :meth:`feed`, for the loop: standard data frames as ``(id, data)`` without a
        frame object each; remote and extended frames are counted in :attr:`ignored`
        (nothing in the loop subscribes to them). Same line splitting, counters and
        resynchronisation as :meth:`feed`."""
        return [(can_id, data) for can_id, data, _ in self.feed_frames(chunk, 0.0)]

    def feed_frames(self, chunk: bytes, stamp: float) -> list[tuple[int, bytes, float]]:
        """:meth:`feed_standard` with each frame's receive stamp, in one compiled scan of
        the chunk (:mod:`hal.transports._slcan_kernel`) instead of one regular-expression
        match per line."""
        if _scan is None:
            return [(i, d, stamp) for i, d in self.feed_standard_reference(chunk)]
        buffer = self._buffer
        if buffer:  # a partial line from the last chunk: scan it with this one
            data = bytes(buffer) + chunk
            buffer.clear()
        else:
            data = chunk
        size = len(data)
        if size > self._capacity:
            self._grow(size)
        frames, consumed, bells, bell_rejects, others = _scan(
            np.frombuffer(data, dtype=np.uint8), self._out, self._spans)
        self.errors += bells
        self.rejected += bell_rejects
        if others:
            spans = self._spans[:2 * others].tolist()
            other: list[codec.SlcanFrame] = []
            line = self._line
            for k in range(0, 2 * others, 2):
                line(data[spans[k]:spans[k + 1]], other)
            self.ignored += len(other)
        if consumed < size:
            buffer += data[consumed:]
            if len(buffer) > codec.MAX_LINE:
                self.rejected += 1
                buffer.clear()
        if not frames:
            return []
        self.frames += frames
        raw = self._out[:frames * _RECORD].tobytes()
        return [((raw[k] << 8) | raw[k + 1], raw[k + 3:k + 3 + raw[k + 2]], stamp)
                for k in range(0, frames * _RECORD, _RECORD)]

    def _grow(self, size: int) -> None:
        self._capacity = size
        self._out = np.zeros((size // 6 + 1) * _RECORD, dtype=np.uint8)
        self._spans = np.zeros(2 * size + 2, dtype=np.int64)

    def feed_standard_reference(self, chunk: bytes) -> list[tuple[int, bytes]]:
        """:meth:`feed_standard` without the compiled scanner (the path without numba, and
        the reference the tests hold it to). As :meth:`feed`, for the loop: standard data frames as ``(id, data)`` without a
        frame object each (one regular-expression match per line instead of
        ``decode_line``'s checks); remote and extended frames are counted in
        :attr:`ignored` (nothing in the loop subscribes to them). Same line splitting,
        counters and resynchronisation as :meth:`feed`."""
        buffer = self._buffer
        buffer += chunk
        out: list[tuple[int, bytes]] = []
        match = _STANDARD.fullmatch
        unhex = binascii.a2b_hex
        find = buffer.find
        start = 0
        bell = find(codec.BELL)
        while True:
            end = find(codec.TERMINATOR, start)
            if 0 <= bell < start:
                bell = find(codec.BELL, start)
            if bell >= 0 and (end < 0 or bell < end):
                end = bell
            if end < 0:
                break
            if end == bell:
                self.errors += 1
                if end > start:
                    self.rejected += 1  # a bell ends whatever came before it
            else:
                m = match(buffer, start, end)
                if m is not None and len(m[3]) == 2 * (m[2][0] - 0x30):
                    self.frames += 1
                    out.append((int(m[1], 16), unhex(m[3])))
                else:  # acks, other frame kinds, garbage: the general path counts them
                    other: list[codec.SlcanFrame] = []
                    self._line(bytes(buffer[start:end]), other)
                    self.ignored += len(other)
            start = end + 1
        del buffer[:start]
        if len(buffer) > codec.MAX_LINE:
            self.rejected += 1
            buffer.clear()
        return out


def encode_message(msg: can.Message) -> bytes:
    """One SLCAN line for a python-can message (both ends of the link use it)."""
    try:
        return codec.encode_frame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id,
                                  msg.is_remote_frame, msg.dlc if msg.is_remote_frame else None)
    except CodecError as exc:
        raise can.CanOperationError(str(exc)) from exc


class SlcanBus(can.BusABC):
    """SLCAN over a tty path (USB-CAN adapter or a pseudo-terminal)."""

    def __init__(self, channel: Any, bitrate: int = 1_000_000, listen_only: bool = False,
                 open_commands: bool = True, **kwargs: Any) -> None:
        if not isinstance(channel, str) or not channel:
            raise can.CanInitializationError("slcan_chunked: channel must be a tty path or socket:// URL")
        if bitrate not in codec.BITRATE_CODES:
            raise can.CanInitializationError(
                f"slcan_chunked: bitrate {bitrate} not one of {sorted(codec.BITRATE_CODES)}")
        self._sock: socket.socket | None = None
        self._fd = self._open(channel)
        self.channel_info = f"slcan_chunked {channel}"
        self._parser = SlcanParser()
        # python-can messages (notifier path) or (id, data, stamp) (the loop's path)
        self._rx: deque[can.Message | tuple[int, bytes, float]] = deque()
        self._pending = bytearray()
        self._tx_lock = threading.Lock()
        self._closed = False
        self.tx_frames = 0
        self.tx_refused = 0
        super().__init__(channel=channel, **kwargs)
        if open_commands:
            # C first: an adapter left open rejects S<n>. The acks are read (and
            # dropped) by the receive path; nothing here waits for them.
            self._write(codec.command("C") + codec.command(f"S{codec.BITRATE_CODES[bitrate]}")
                        + codec.command("L" if listen_only else "O"))

    def _open(self, channel: str) -> int:
        """A non-blocking fd: the tty (raw mode), or a TCP connection for socket://."""
        try:
            if channel.startswith(SOCKET_PREFIX):
                self._sock = socket.create_connection(parse_socket_url(channel), timeout=2.0)
                self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._sock.setblocking(False)
                return self._sock.fileno()
            if channel.startswith(UNIX_PREFIX):
                path = parse_unix_url(channel)
                self._sock = unix_stream_socket()
                self._sock.settimeout(2.0)
                self._sock.connect(path)
                self._sock.setblocking(False)
                return self._sock.fileno()
            fd = os.open(channel, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except (OSError, TransportError) as exc:
            if self._sock is not None:
                self._sock.close()
                self._sock = None
            raise can.CanInitializationError(f"slcan_chunked: cannot open {channel}: {exc}") from exc
        with contextlib.suppress(termios.error):
            tty.setraw(fd)  # binary-safe: no echo, no CR translation
        return fd

    # --- transmit -------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        line = encode_message(msg)
        if not self._write(line):
            self.tx_refused += 1
            raise can.CanOperationError(f"{self.channel_info}: transmit buffer full")
        self.tx_frames += 1

    def send_frame(self, can_id: int, data: bytes, flush: bool = True) -> None:
        """A standard data frame without a python-can message; ``flush=False`` keeps it
        queued (in order) until the next flushing send or receive, so a tick's frames
        leave in one write (each write to the adapter wakes its reader)."""
        if not 0 <= can_id <= 0x7FF or len(data) > 8:
            raise can.CanOperationError(f"{self.channel_info}: frame 0x{can_id:X} with "
                                        f"{len(data)} B is not a standard CAN frame")
        line = b"t%03X%d%s\r" % (can_id, len(data), data.hex().upper().encode())
        if not self._write(line, flush):
            self.tx_refused += 1
            raise can.CanOperationError(f"{self.channel_info}: transmit buffer full")
        self.tx_frames += 1

    def _write(self, line: bytes, flush: bool = True) -> bool:
        """Queue ``line`` behind any unsent bytes and write what the port takes now."""
        with self._tx_lock:
            if self._closed:
                raise can.CanOperationError(f"{self.channel_info}: closed")
            if len(self._pending) + len(line) > MAX_PENDING:
                self._flush_locked()
                if len(self._pending) + len(line) > MAX_PENDING:
                    return False
            self._pending += line
            if flush:
                self._flush_locked()
            return True

    def _flush_locked(self) -> None:
        if not self._pending:
            return
        try:
            written = os.write(self._fd, self._pending)
        except BlockingIOError:
            return
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: write failed: {exc}") from exc
        del self._pending[:written]

    # --- receive --------------------------------------------------------------------
    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._rx:
            return self._message(self._rx.popleft()), False
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._closed:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                readable, _, _ = select.select([self._fd], [], [], remaining)
            except (OSError, ValueError) as exc:  # closed under us
                raise can.CanOperationError(f"{self.channel_info}: select failed: {exc}") from exc
            if readable:
                self._read_available()
                if self._pending:
                    with self._tx_lock:
                        self._flush_locked()
                if self._rx:
                    return self._message(self._rx.popleft()), False
            if deadline is not None and time.monotonic() >= deadline:
                break
        return None, False

    def _message(self, item: can.Message | tuple[int, bytes, float]) -> can.Message:
        if isinstance(item, can.Message):
            return item
        return can.Message(timestamp=item[2], arbitration_id=item[0], is_extended_id=False,
                           data=item[1], channel=self.channel_info)

    def recv_frames(self, max_frames: int) -> list[tuple[int, bytes, float]]:
        """Up to ``max_frames`` standard data frames as ``(id, data, stamp)``, without
        blocking: what was decoded before, then one read of what the port holds (only
        when fewer than ``max_frames`` are queued, so a backlog stays in the kernel and
        this call's work is bounded). Frames beyond ``max_frames`` wait for the next call
        (:attr:`rx_backlog`). The loop's receive path (:meth:`SharedCanBus.poll`)."""
        rx = self._rx
        if not rx and not self._closed:  # the common tick: decode straight into the result
            out = self._read_standard()
            if len(out) > max_frames:
                rx.extend(out[max_frames:])
                del out[max_frames:]
            if self._pending:
                with self._tx_lock:
                    self._flush_locked()
            return out
        if len(rx) < max_frames and not self._closed:
            self._read_available(standard_only=True, backoff=False)
        if self._pending:
            with self._tx_lock:
                self._flush_locked()
        out = []
        while rx and len(out) < max_frames:
            item = rx.popleft()
            if isinstance(item, can.Message):  # decoded by the notifier path before
                if item.is_error_frame or item.is_remote_frame or item.is_extended_id:
                    continue
                item = (item.arbitration_id, bytes(item.data), item.timestamp)
            out.append(item)
        return out

    @property
    def rx_backlog(self) -> int:
        """Frames decoded and not yet handed out."""
        return len(self._rx)

    def _read_standard(self) -> list[tuple[int, bytes, float]]:
        """One non-blocking read, decoded to (id, data, stamp); [] when nothing is there."""
        try:
            chunk = os.read(self._fd, 4096)
        except BlockingIOError:
            return []
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: read failed: {exc}") from exc
        if not chunk:
            raise can.CanOperationError(f"{self.channel_info}: port closed by the other side")
        return self._parser.feed_frames(chunk, time.time())

    def _read_available(self, standard_only: bool = False, backoff: bool = True) -> None:
        try:
            chunk = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            if backoff:
                time.sleep(_ERROR_BACKOFF_S)  # a hung-up port stays readable: do not spin on it
            raise can.CanOperationError(f"{self.channel_info}: read failed: {exc}") from exc
        if not chunk:
            if backoff:
                time.sleep(_ERROR_BACKOFF_S)
            raise can.CanOperationError(f"{self.channel_info}: port closed by the other side")
        stamp = time.time()
        if standard_only:
            self._rx.extend(self._parser.feed_frames(chunk, stamp))
            return
        for frame in self._parser.feed(chunk):
            self._rx.append(can.Message(timestamp=stamp, arbitration_id=frame.can_id,
                                        is_extended_id=frame.extended,
                                        is_remote_frame=frame.remote, dlc=frame.length,
                                        data=None if frame.remote else frame.data,
                                        channel=self.channel_info))

    # --- housekeeping ---------------------------------------------------------------
    @property
    def parser(self) -> SlcanParser:
        return self._parser

    def fileno(self) -> int:
        return self._fd

    def shutdown(self) -> None:
        if self._closed:
            return
        with contextlib.suppress(can.CanError, OSError):
            self._write(codec.command("C"))
        with self._tx_lock:
            self._closed = True
            with contextlib.suppress(OSError):
                if self._sock is not None:
                    self._sock.close()
                else:
                    os.close(self._fd)
        super().shutdown()
