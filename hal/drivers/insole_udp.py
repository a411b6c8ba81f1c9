"""Insole receiver over UDP: INSL frames (hal.codecs.insole_udp) into InsoleFrames.

Rules (REFERENCE_DATA.md section 5): reject on CRC / magic / length; a gap in
the sequence is loss; a sequence at or before the last is late or duplicate and
dropped; stale beyond about two periods; one-way delay from a minimum filter on
``t_rx - t_send``.
"""

from __future__ import annotations

import socket
import time

import numpy as np
from pydantic import Field

from framework.signals import Health, InsoleFrame, SampleMeta
from hal.codecs import CodecError
from hal.codecs import insole_udp as codec
from hal.drivers.base import DeviceContext, DriverConfig, StreamingDevice, WindowMin
from hal.interfaces import Insole
from hal.transports.udp import MAX_DATAGRAM, bound_port, open_udp_receiver

#: A sequence this far below the last one means the sender restarted.
_RESTART_GAP = 10_000


class InsoleUdpConfig(DriverConfig):
    host: str = Field("127.0.0.1", description="address to bind")
    port: int = Field(9870, ge=0, le=65535, description="0 = any free port (tests)")
    delay_window: int = Field(400, ge=1, description="samples in the one-way delay minimum filter")


class InsoleUdpDriver(StreamingDevice[InsoleFrame], Insole):
    Config = InsoleUdpConfig
    config: InsoleUdpConfig

    def __init__(self, name: str, config: InsoleUdpConfig, context: DeviceContext) -> None:
        super().__init__(name, config, context)
        self._last_seq: int | None = None
        self._delay = WindowMin(config.delay_window)
        self._sock: socket.socket | None = None
        self.port = config.port

    # Device surface -----------------------------------------------------------------
    def bind(self) -> int:
        """Open the socket (the sender needs the port) without starting the receiver."""
        if self._sock is None:
            self._sock = open_udp_receiver(self.config.host, self.config.port)
            self.port = bound_port(self._sock)
        return self.port

    def _open(self) -> None:
        self.bind()  # the receiver thread starts in start(), after this

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def stop(self) -> None:
        super().stop()
        self._close()  # a socket bound without start() is closed too

    @property
    def one_way_delay_s(self) -> float:
        """Minimum of ``t_rx - t_send`` (valid as a delay when the clocks are synced)."""
        return self._delay.value

    # Receive path ---------------------------------------------------------------------
    def _receive(self) -> None:
        assert self._sock is not None
        try:
            datagram = self._sock.recv(MAX_DATAGRAM)
        except TimeoutError:
            return
        self.handle_datagram(datagram, time.time_ns(), self._clock())

    def handle_datagram(self, datagram: bytes, t_rx_ns: int, t_rx_s: float) -> InsoleFrame | None:
        """Decode, check order, stamp and publish one datagram (also the fuzz entry)."""
        try:
            packet = codec.decode(datagram)
        except CodecError:
            self.stats.errors += 1
            return None
        if not self._accept_seq(packet.seq):
            return None
        transit_s = (t_rx_ns - packet.t_send_ns) * 1e-9
        d_min = self._delay.push(transit_s)
        # Age = time in the sender + this frame's extra transit over the fastest one,
        # + the fastest transit itself when both clocks are synced.
        age_s = (packet.t_send_ns - packet.t_sample_ns) * 1e-9 + (transit_s - d_min)
        if packet.clock_synced:
            age_s += max(d_min, 0.0)
        frame = self._frame(packet, t_rx_s - max(age_s, 0.0), t_rx_s)
        if frame is None:
            self.stats.errors += 1
            return None
        self._publish(frame, t_rx_s, frame.meta.t_sample_s)
        return frame

    def _accept_seq(self, seq: int) -> bool:
        last = self._last_seq
        if last is not None and seq <= last and last - seq < _RESTART_GAP:
            self.stats.dropped += 1
            return False
        if last is not None and seq > last:
            self.stats.lost += seq - last - 1
        self._last_seq = seq
        return True

    def _frame(self, packet: codec.InsolePacket, t_sample_s: float, t_rx_s: float) -> InsoleFrame | None:
        cells = packet.cells_kpa
        summary = (packet.fz_n, packet.my_nm, packet.cop_x_m, packet.cop_y_m)
        if cells is None or not all(np.isfinite(summary)):
            return None
        health = Health.FAULT if packet.fault else Health.OK
        reason = "insole reports a fault" if packet.fault else ""
        meta = SampleMeta(t_sample_s, t_rx_s, packet.seq, health, reason)
        return InsoleFrame(np.asarray(cells, dtype=np.float64), packet.fz_n, packet.my_nm,
                           packet.cop_x_m, packet.cop_y_m, meta, packet.saturated)
