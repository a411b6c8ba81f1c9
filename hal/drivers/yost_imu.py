"""Yost 3-Space IMU over serial, 2.x binary protocol.

``start()`` stops any stream, sets the response header bits (0x4F, so the
stream can be resynchronised), the stream slots (tared quaternion, corrected
gyro, corrected accel: 48 B per packet) and the timing, then starts
streaming. A receiver thread blocks in ``select`` and feeds whole chunks to
:class:`hal.codecs.yost.StreamParser`;
device timestamps are mapped onto the loop clock with a minimum filter. A
serial error (USB unplugged) closes, reopens and reconfigures the port.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import time

import numpy as np
import serial
from pydantic import Field

from framework.signals import Health, ImuSample, SampleMeta
from hal.codecs import yost
from hal.drivers.base import ClockMapper, DeviceContext, DriverConfig, StreamingDevice
from hal.interfaces import Imu
from hal.transports import TransportError
from hal.transports.serial_port import open_serial

log = logging.getLogger(__name__)
_WRAP_US = 1 << 32
_READ_WAIT_S = 0.05  # the receiver thread checks for stop this often


class YostImuConfig(DriverConfig):
    port: str = Field(description="serial device path or pyserial URL")
    baudrate: int = Field(460800, gt=0, description="48 B at 750 Hz needs >= 460800 over RS232")
    rate_hz: float = Field(750.0, gt=0.0, le=1000.0)
    slots: list[int] = Field(default_factory=lambda: [yost.CMD_TARED_QUATERNION,
                                                      yost.CMD_CORRECTED_GYRO,
                                                      yost.CMD_CORRECTED_ACCEL])
    header_bits: int = Field(yost.HEADER_BITS_DEFAULT, ge=0, le=0x7F)
    reopen_after_s: float = Field(0.5, gt=0.0)


class YostImuDriver(StreamingDevice[ImuSample], Imu):
    Config = YostImuConfig
    config: YostImuConfig

    def __init__(self, name: str, config: YostImuConfig, context: DeviceContext) -> None:
        super().__init__(name, config, context)
        self.parser = yost.StreamParser(config.slots, config.header_bits)
        self._mapper = ClockMapper(window=int(config.rate_hz * 2))
        self._serial: serial.Serial | None = None
        self._seq = 0
        self._last_stamp_us: int | None = None
        self._unwrapped_us = 0
        self.reopens = 0

    def _open(self) -> None:
        self._serial = open_serial(self.config.port, self.config.baudrate)
        self._configure()

    def _configure(self) -> None:
        assert self._serial is not None
        interval_us = round(1e6 / self.config.rate_hz)
        self.parser.expect_ack(1)  # start_streaming is sent with a response header
        for packet in (yost.stop_streaming(), yost.set_header_bits(self.config.header_bits),
                       yost.set_stream_slots(self.config.slots),
                       yost.set_stream_timing(interval_us), yost.start_streaming()):
            self._serial.write(packet)
        self._serial.flush()

    def _close(self) -> None:
        if self._serial is not None:
            try:
                self._serial.write(yost.stop_streaming())
                self._serial.close()
            except (serial.SerialException, OSError):
                pass
            self._serial = None

    def _extra_errors(self) -> int:
        return self.parser.resyncs

    def _receive(self) -> None:
        if self._serial is None:
            self._reopen()
            return
        try:
            chunk = self._read_chunk(self._serial)
        except (serial.SerialException, OSError) as exc:
            log.warning("imu %s: serial error %s; reopening", self.name, exc)
            self._close_quietly()
            return
        if chunk:
            self.handle_bytes(chunk, self._clock())

    @staticmethod
    def _read_chunk(port: serial.Serial) -> bytes:
        """Block in the kernel until bytes arrive (or 50 ms), then take all of them:
        a packet written at once arrives in one read, not byte by byte."""
        try:
            fd = port.fileno()
        except (AttributeError, OSError, ValueError, serial.SerialException):
            return bytes(port.read(max(1, port.in_waiting)))  # URL ports without an fd
        readable, _, _ = select.select([fd], [], [], _READ_WAIT_S)
        if not readable:
            return b""
        try:
            chunk = os.read(fd, 4096)
        except BlockingIOError:
            return b""
        if not chunk:
            raise serial.SerialException("port closed (end of file)")
        return chunk

    def _reopen(self) -> None:
        time.sleep(self.config.reopen_after_s)
        try:
            self._open()
            self.reopens += 1
        except (TransportError, serial.SerialException, OSError) as exc:
            log.debug("imu %s: reopen failed: %s", self.name, exc)
            self._serial = None

    def _close_quietly(self) -> None:
        if self._serial is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                self._serial.close()
        self._serial = None

    def handle_bytes(self, chunk: bytes, t_rx_s: float) -> list[ImuSample]:
        """Parse bytes, stamp and publish samples (also the fuzz entry)."""
        out = []
        for raw in self.parser.feed(chunk):
            sample = self._accept(raw, t_rx_s)
            if sample is not None:
                out.append(sample)
        return out

    def _accept(self, raw: yost.StreamSample, t_rx_s: float) -> ImuSample | None:
        values = (*raw.quat_wxyz, *raw.gyro_rad_s, *raw.accel_m_s2)
        if not all(np.isfinite(values)):
            self.stats.errors += 1
            return None
        stamp = self._unwrap(raw.timestamp_us)
        if stamp is None:
            self.stats.dropped += 1  # repeated or older timestamp: a frozen stream
            return None
        t_remote = stamp * 1e-6
        self._mapper.update(t_remote, t_rx_s)
        t_sample = min(self._mapper.to_local(t_remote), t_rx_s)
        self._seq += 1
        health = Health.OK if raw.success else Health.FAULT
        reason = "" if raw.success else "IMU header reports failure"
        sample = ImuSample(np.array(raw.quat_wxyz), np.array(raw.gyro_rad_s),
                           np.array(raw.accel_m_s2), SampleMeta(t_sample, t_rx_s, self._seq, health, reason))
        self._publish(sample, t_rx_s, t_sample)
        return sample

    def _unwrap(self, stamp_us: int) -> int | None:
        last = self._last_stamp_us
        self._last_stamp_us = stamp_us
        if last is None:
            self._unwrapped_us = stamp_us
            return stamp_us
        step = (stamp_us - last) % _WRAP_US
        if step == 0 or step > _WRAP_US // 2:
            self._last_stamp_us = last  # keep the newest good stamp
            return None
        self._unwrapped_us += step
        return self._unwrapped_us
