"""Insole receiver over UDP: INSL frames (hal.codecs.insole_udp) into InsoleFrames.

Rules (REFERENCE_DATA.md section 5): reject on CRC / magic / length; a gap in
the sequence is loss; a sequence at or before the last is late or duplicate and
dropped; stale beyond about two periods; one-way delay from a minimum filter on
``t_rx - t_send``.

The insole network is an input anyone on it can write to, so before a datagram
becomes a sample it passes, in order: the sender address (only the configured
insole computer), the HMAC tag (when a key is configured), the codec (magic,
length, CRC), the times (transit and in-sender age plausible, so one forged
``t_send`` cannot poison the delay filter), the sequence (a jump is followed
only after ``resync_after`` consecutive in-order frames, so one forged sequence
number cannot make the driver drop the genuine stream), and the content (the
layout's cell count, cells and summary finite and within physical range).
Every rejection is counted by reason (:attr:`InsoleUdpDriver.rejected`) and in
``DeviceHealth.errors``; none raises into the loop.

Until the loop runs a receiver thread blocks in ``recvfrom``; from
:meth:`InsoleUdpDriver.enter_loop` on the socket is non-blocking and the loop's
``poll`` takes at most ``rx_max_per_poll`` datagrams per tick (the rest stay in
the socket's buffer for the next tick; what overflows that buffer is lost and
counted by the sequence numbers).
"""

from __future__ import annotations

import ipaddress
import math
import socket
import struct
import sys
import time
import zlib
from collections import Counter

import numpy as np
from pydantic import Field, model_validator

from framework.config.device import InsoleGeometry
from framework.signals import Health, InsoleFrame, SampleMeta
from hal.codecs import CodecError
from hal.codecs import insole_udp as codec
from hal.drivers.base import (
    DeviceContext,
    DriverConfig,
    DriverConfigError,
    StreamingDevice,
    WindowMin,
)
from hal.interfaces import Insole
from hal.transports.udp import MAX_DATAGRAM, bound_port, open_udp_receiver

#: Largest |CoP| coordinate accepted, m: an insole is < 0.35 m long, so beyond this
#: the summary is not a centre of pressure on this foot.
_MAX_COP_M = 0.5


class InsoleUdpConfig(DriverConfig):
    host: str = Field("127.0.0.1", description="address to bind: the insole network's interface "
                      "(a wildcard address is refused unless allow_any_interface)")
    port: int = Field(9870, ge=0, le=65535, description="0 = any free port (tests)")
    sender: str | None = Field(None, description="the insole computer's address; datagrams from "
                               "any other are dropped and counted. Default: loopback senders only "
                               "(required when host is not a loopback address)")
    allow_any_interface: bool = Field(False, description="permit host 0.0.0.0 / :: (bench set-ups)")
    hmac_key_file: str | None = Field(None, description="file holding the HMAC-SHA256 key as hex")
    hmac_key_env: str | None = Field(None, description="environment variable holding the key as hex")
    delay_window: int = Field(400, ge=1, description="samples in the one-way delay minimum filter")
    resync_after: int = Field(5, ge=1, le=1000, description="consecutive in-order frames needed "
                              "before a sequence jump or restart is followed")
    max_seq_gap: int = Field(400, ge=1, description="largest forward jump taken as loss, frames "
                             "(larger jumps need resync_after in-order frames)")
    max_transit_s: float = Field(1.0, gt=0.0, le=60.0, description="t_rx - t_send beyond which a "
                                 "frame is implausible (synced clocks: absolute; else relative "
                                 "to the filter's minimum)")
    n_cells: int | None = Field(None, ge=1, le=4096, description="cells per frame (default: the "
                                "device file's insole geometry)")
    rx_max_per_poll: int = Field(8, ge=1, le=1024, description=(
        "datagrams decoded per loop tick at most (200 Hz scans at 1 kHz: 0 or 1); the rest "
        "wait in the socket for the next tick"))

    @model_validator(mode="after")
    def _interfaces(self) -> InsoleUdpConfig:
        try:
            host = ipaddress.ip_address(self.host)
        except ValueError as exc:
            raise ValueError(f"host '{self.host}' is not an IP address (bind the insole "
                             "network's interface address)") from exc
        if host.is_unspecified and not self.allow_any_interface:
            raise ValueError(f"host {self.host} binds every interface: give the insole network's "
                             "address (or set allow_any_interface)")
        if self.sender is not None:
            try:
                ipaddress.ip_address(self.sender)
            except ValueError as exc:
                raise ValueError(f"sender '{self.sender}' is not an IP address") from exc
        elif not host.is_loopback:
            raise ValueError(f"host {self.host} is not loopback: give 'sender', the insole "
                             "computer's address")
        if self.hmac_key_file and self.hmac_key_env:
            raise ValueError("give hmac_key_file or hmac_key_env, not both")
        return self


#: The INSL layout of hal.codecs.insole_udp, for the driver's decode of the usual frame.
_HEADER = struct.Struct("<4sBBHIQQHH").unpack_from
_SUMMARY = struct.Struct("<4f").unpack_from
_CRC = struct.Struct("<I").unpack_from
_BODY = codec.HEADER_LENGTH + 16  # the cells start after the header and the summary
_BOTH = codec.TYPE_CELLS | codec.TYPE_SUMMARY
_LITTLE = sys.byteorder == "little"  # the raw counts are read as native u16 for their maximum


class InsoleUdpDriver(StreamingDevice[InsoleFrame], Insole):
    Config = InsoleUdpConfig
    config: InsoleUdpConfig

    def __init__(self, name: str, config: InsoleUdpConfig, context: DeviceContext) -> None:
        super().__init__(name, config, context)
        try:  # a missing or bad key file is a start-up error, before any socket is opened
            self._key = codec.load_key(config.hmac_key_file, config.hmac_key_env)
        except codec.KeyLoadError as exc:
            raise DriverConfigError(f"device '{name}' ({type(self).__name__}): {exc}") from exc
        geometry = context.device.foot.insole if context.device is not None else InsoleGeometry()
        self.n_cells = config.n_cells or geometry.expected_cells
        self.max_cell_kpa = geometry.full_scale_kpa + codec.CELL_UNIT_KPA  # + one rounding unit
        # Every cell at full scale: no genuine Fz can be larger (cell area from the pitch).
        self.max_fz_n = self.n_cells * geometry.full_scale_kpa * 1e3 * geometry.cell_pitch_m ** 2
        self._sender = ipaddress.ip_address(config.sender) if config.sender else None
        self._sender_seen: str | None = None
        self._last_seq: int | None = None
        self._candidate: tuple[int, int] | None = None  # (last seq of a new run, its length)
        self._offset_run: tuple[float, int] | None = None  # (transit, run) of a clock jump
        self._delay = WindowMin(config.delay_window)
        self._sock: socket.socket | None = None
        self.port = config.port
        #: Datagrams refused before becoming a sample, by reason.
        self.rejected: Counter[str] = Counter()
        self.resyncs = 0

    # Device surface -----------------------------------------------------------------
    def bind(self) -> int:
        """Open the socket (the sender needs the port) without starting the receiver."""
        if self._sock is None:
            self._sock = open_udp_receiver(self.config.host, self.config.port)
            self.port = bound_port(self._sock)
        return self.port

    def _open(self) -> None:
        self.bind()  # the receiver thread starts in start(), after this

    def _enter_loop(self) -> None:
        if self._sock is not None:
            self._sock.setblocking(False)  # the thread is gone: poll never waits

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def stop(self) -> None:
        super().stop()
        self._close()  # a socket bound without start() is closed too

    @property
    def authenticated(self) -> bool:
        return self._key is not None

    @property
    def one_way_delay_s(self) -> float:
        """Minimum of ``t_rx - t_send`` (valid as a delay when the clocks are synced)."""
        return self._delay.value

    def _extra_errors(self) -> int:
        # Codec errors are already in stats.errors, late frames and jumps in stats.dropped.
        return sum(n for reason, n in self.rejected.items() if reason not in ("codec", "late", "jump"))

    # Receive path ---------------------------------------------------------------------
    def _receive(self) -> None:
        assert self._sock is not None
        try:
            datagram, source = self._sock.recvfrom(MAX_DATAGRAM)
        except TimeoutError:
            return
        self.handle_datagram(datagram, time.time_ns(), self._clock(), source[0])

    def _drain(self, now_s: float) -> None:
        sock = self._sock
        if sock is None:
            return
        recv, handle = sock.recvfrom, self.handle_datagram
        for _ in range(self.config.rx_max_per_poll):
            try:
                datagram, source = recv(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.stats.errors += 1
                return
            # in the socket by the tick's time: received at it on the loop clock; the
            # transit (against the sender's wall clock) with the wall time of the read
            handle(datagram, time.time_ns(), now_s, source[0])
        self.deferred_polls += 1  # at the bound: the rest is read next tick

    def _sender_ok(self, address: str | None) -> bool:
        if address is None:  # direct call (fuzzing the decoder): no network source
            return True
        if address == self._sender_seen:
            return True  # the address string accepted last time (parsing it costs ~10 us)
        try:
            ip = ipaddress.ip_address(address)
        except ValueError:
            return False
        ok = ip == self._sender if self._sender is not None else ip.is_loopback
        if ok:
            self._sender_seen = address
        return ok

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def handle_datagram(self, datagram: bytes, t_rx_ns: int, t_rx_s: float,
                        source: str | None = None) -> InsoleFrame | None:
        """Check, decode, order, stamp and publish one datagram (also the fuzz entry);
        None when refused (counted)."""
        if not self._sender_ok(source):
            self._reject("sender")
            return None
        if self._key is not None:
            try:
                datagram = codec.verify(datagram, self._key)
            except CodecError:
                self._reject("auth")
                return None
        decoded = self._decode_expected(datagram)
        if decoded is not None:
            packet, cells_max = decoded
        else:  # anything but the layout's usual frame: the codec decides (and names the error)
            try:
                packet = codec.decode(datagram)
            except CodecError:
                self.stats.errors += 1
                self._reject("codec")
                return None
            cells_max = None
        transit_s = (t_rx_ns - packet.t_send_ns) * 1e-9
        if not self._times_ok(packet, transit_s):
            self._reject("time")
            return None
        if not self._content_ok(packet, cells_max):
            self._reject("content")
            return None
        if not self._accept_seq(packet.seq):
            return None
        d_min = self._delay.push(transit_s)
        # Age = time in the sender + this frame's extra transit over the fastest one,
        # + the fastest transit itself when both clocks are synced.
        age_s = (packet.t_send_ns - packet.t_sample_ns) * 1e-9 + (transit_s - d_min)
        if packet.clock_synced:
            age_s += max(d_min, 0.0)
        frame = self._frame(packet, t_rx_s - max(age_s, 0.0), t_rx_s)
        self._publish(frame, t_rx_s, frame.meta.t_sample_s)
        return frame

    def _times_ok(self, packet: codec.InsolePacket, transit_s: float) -> bool:
        limit = self.config.max_transit_s
        in_sender_s = (packet.t_send_ns - packet.t_sample_ns) * 1e-9
        if not 0.0 <= in_sender_s <= limit:  # sent before it was scanned, or held for long
            return False
        if packet.clock_synced:
            return -limit <= transit_s <= limit
        # Unsynced clocks: transit = offset + delay, judged against the filter's minimum.
        d_min = self._delay.value
        if math.isnan(d_min) or d_min - limit <= transit_s <= d_min + limit:
            self._offset_run = None
            return True
        # The sender's clock may really have jumped: follow it after resync_after frames
        # that agree with each other (one forged t_send cannot).
        run = self._offset_run
        if run is not None and abs(transit_s - run[0]) <= limit:
            run = (transit_s, run[1] + 1)
        else:
            run = (transit_s, 1)
        self._offset_run = run
        if run[1] >= self.config.resync_after:
            self._delay = WindowMin(self.config.delay_window)
            self._offset_run = None
            return True
        return False

    def _decode_expected(self, datagram: bytes) -> tuple[codec.InsolePacket, float] | None:
        """:func:`hal.codecs.insole_udp.decode` for the one frame the loop gets every
        time (summary and this layout's cells, the right length, the CRC good), with the
        cells' maximum (kPa) from the raw counts; None for anything else (the codec
        decodes it). The same packet as the codec's (tests); fewer numpy calls in the
        loop's tick (each is cold after the loop's sleep)."""
        n = self.n_cells
        end = _BODY + 2 * n
        if len(datagram) != end + 4 or not _LITTLE:
            return None
        magic, version, type_bits, hdr_len, seq, t_sample, t_send, n_cells, flags = _HEADER(datagram)
        if (magic != codec.MAGIC or version != codec.VERSION or hdr_len != codec.HEADER_LENGTH
                or type_bits != _BOTH or n_cells != n):
            return None
        view = memoryview(datagram)
        if _CRC(datagram, end)[0] != zlib.crc32(view[:end]):
            return None
        fz, my, cop_x, cop_y = _SUMMARY(datagram, codec.HEADER_LENGTH)
        cells = np.frombuffer(datagram, dtype="<u2", count=n, offset=_BODY) * codec.CELL_UNIT_KPA
        # max(raw) * unit = max(raw * unit): rounding is monotonic (cells.max() of the codec path)
        cells_max = max(view[_BODY:end].cast("H")) * codec.CELL_UNIT_KPA if n else 0.0
        return codec.InsolePacket(seq, t_sample, t_send, flags, cells, fz, my, cop_x, cop_y), cells_max

    def _content_ok(self, packet: codec.InsolePacket, cells_max: float | None = None) -> bool:
        cells = packet.cells_kpa
        if cells is None or cells.shape != (self.n_cells,):
            return False
        if cells_max is None:
            cells_max = float(cells.max(initial=0.0))
        if cells_max > self.max_cell_kpa:
            return False
        fz, my, cop_x, cop_y = packet.fz_n, packet.my_nm, packet.cop_x_m, packet.cop_y_m
        isfinite = math.isfinite
        if not (isfinite(fz) and isfinite(my) and isfinite(cop_x) and isfinite(cop_y)):
            return False
        tolerance = 1e-3 * self.max_fz_n  # f32 rounding of a zero-load summary
        return (-tolerance <= fz <= self.max_fz_n + tolerance
                and abs(cop_x) <= _MAX_COP_M and abs(cop_y) <= _MAX_COP_M
                and abs(my) <= (self.max_fz_n + tolerance) * _MAX_COP_M)

    def _accept_seq(self, seq: int) -> bool:
        last = self._last_seq
        if last is None or last < seq <= last + self.config.max_seq_gap:
            if last is not None:
                self.stats.lost += seq - last - 1
            self._last_seq = seq
            self._candidate = None
            return True
        # Late, duplicate, a restart or a jump: follow a new numbering only once it has
        # shown resync_after consecutive in-order frames.
        cand = self._candidate
        in_order = cand is not None and cand[0] < seq <= cand[0] + 2  # one loss allowed
        cand = (seq, cand[1] + 1) if cand is not None and in_order else (seq, 1)
        if cand[1] >= self.config.resync_after:
            self._last_seq = seq
            self._candidate = None
            self.resyncs += 1
            return True
        self._candidate = cand
        self.stats.dropped += 1
        self._reject("late" if seq <= last else "jump")
        return False

    def _frame(self, packet: codec.InsolePacket, t_sample_s: float, t_rx_s: float) -> InsoleFrame:
        assert packet.cells_kpa is not None  # _content_ok
        health = Health.FAULT if packet.fault else Health.OK
        reason = "insole reports a fault" if packet.fault else ""
        meta = SampleMeta(t_sample_s, t_rx_s, packet.seq, health, reason)
        return InsoleFrame(np.asarray(packet.cells_kpa, dtype=np.float64), packet.fz_n, packet.my_nm,
                           packet.cop_x_m, packet.cop_y_m, meta, packet.saturated)
