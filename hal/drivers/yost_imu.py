"""Yost 3-Space IMU over serial, 2.x binary protocol.

``start()`` stops any stream, reads the firmware version (0xDF, the query the
vendor's host library starts with), hardware version (0xE6) and serial number
(0xED) and refuses a device that is not a 3-Space 2.x sensor (or not the
configured serial); sets the response header bits (0x4F, so the stream can be
resynchronised), the stream slots (tared quaternion, corrected gyro, corrected
accel: 48 B per packet) and the timing, reads all three back (0xDE, 0x51,
0x53) and refuses a mismatch, then starts streaming. Until the loop runs, a
receiver thread blocks in ``select`` and feeds whole chunks to
:class:`hal.codecs.yost.StreamParser`; from :meth:`YostImuDriver.enter_loop` on,
the loop's ``poll`` reads what the port holds (non-blocking, at most
``rx_max_bytes_per_poll``) and feeds the same parser. Device timestamps are
mapped onto the loop clock with a minimum filter. A serial error (USB
unplugged) closes, reopens and reconfigures the port (in the loop: on a
one-shot thread, so the start-up queries never block a tick).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import struct
import threading
import time

import numpy as np
import serial
from pydantic import Field

from framework.signals import Health, ImuSample, SampleMeta
from hal.codecs import yost
from hal.drivers.base import ClockMapper, DeviceContext, DriverConfig, StreamingDevice
from hal.errors import DeviceOpenError, HalError
from hal.interfaces import Imu
from hal.transports.serial_port import open_serial

log = logging.getLogger(__name__)
_WRAP_US = 1 << 32
_READ_WAIT_S = 0.05  # the receiver thread checks for stop this often
#: Beyond the 3-Space's largest ranges (2000 deg/s = 34.9 rad/s, 24 g = 235 m/s^2) with
#: margin; the tared quaternion is unit to f32 rounding, far from it it is not an attitude.
_MAX_GYRO_RAD_S = 40.0
_MAX_ACCEL_M_S2 = 300.0
_QUAT_NORM_TOL = 0.05
#: Larger forward steps of the device timestamp are followed after _JUMP_RUN packets.
_MAX_STEP_US = 1_000_000
_JUMP_RUN = 5


def _plausible(raw: yost.StreamSample) -> bool:
    # plain floats (this runs in the loop's tick; numpy per element costs more than the maths)
    w, x, y, z = raw.quat_wxyz
    gx, gy, gz = raw.gyro_rad_s
    ax, ay, az = raw.accel_m_s2
    return (abs(math.sqrt(w * w + x * x + y * y + z * z) - 1.0) <= _QUAT_NORM_TOL
            and max(abs(gx), abs(gy), abs(gz)) <= _MAX_GYRO_RAD_S
            and max(abs(ax), abs(ay), abs(az)) <= _MAX_ACCEL_M_S2)


#: The default stream (header bits 0x4F: success, timestamp, echo, checksum, length; then
#: tared quaternion x y z w, corrected gyro, corrected accel in g) as one struct.
_DEFAULT_SLOTS = (yost.CMD_TARED_QUATERNION, yost.CMD_CORRECTED_GYRO, yost.CMD_CORRECTED_ACCEL)
_DEFAULT_PACKET = struct.Struct(">BIBBB4f3f3f")


class _StreamParser(yost.StreamParser):
    """The codec's parser (same resynchronisation and acknowledgements) with the default
    stream decoded by one ``struct`` call: the codec builds dictionaries per header, which
    costs more than the rest of the packet's path in the loop's tick. Other header bits
    or slots: the codec's decoder."""

    def __init__(self, slots: list[int], header_bits: int) -> None:
        super().__init__(slots, header_bits)
        self._fast = header_bits == yost.HEADER_BITS_DEFAULT and self.slots == _DEFAULT_SLOTS
        if self._fast and self.packet_len != _DEFAULT_PACKET.size:
            self._fast = False

    def feed(self, chunk: bytes) -> list[yost.StreamSample]:
        """The codec's :meth:`~hal.codecs.yost.StreamParser.feed` for the default stream
        with no acknowledgement expected (the loop's case), the packet checked and
        unpacked in place in the buffer: same samples, resynchronisation and counters."""
        if not self._fast or self._acks_expected > 0:
            return super().feed(chunk)
        buf = self._buffer
        buf += chunk
        out: list[yost.StreamSample] = []
        size, data_len, unpack = self.packet_len, self.data_len, _DEFAULT_PACKET.unpack_from
        echo_ok, g, sample = yost.STREAM_ECHO, yost.STANDARD_GRAVITY, yost.StreamSample
        while len(buf) >= size:
            (status, stamp, echo, check, length, x, y, z, w, gx, gy, gz, ax, ay, az) = unpack(buf)
            if echo == echo_ok and length == data_len and check == sum(buf[8:size]) & 0xFF:
                self._synced = True
                out.append(sample(stamp, status == 0, (w, x, y, z), (gx, gy, gz), (ax * g, ay * g, az * g)))
                del buf[:size]
                continue
            del buf[0]
            self.skipped_bytes += 1
            if self._synced:
                self.resyncs += 1
                self._synced = False
        return out

    def _try_decode(self, raw: bytes) -> yost.StreamSample | None:
        if not self._fast:
            return super()._try_decode(raw)
        (status, stamp, echo, check, length, x, y, z, w, gx, gy, gz, ax, ay, az) = _DEFAULT_PACKET.unpack(raw)
        if echo != yost.STREAM_ECHO or length != self.data_len or check != sum(raw[8:]) & 0xFF:
            return None
        g = yost.STANDARD_GRAVITY
        return yost.StreamSample(stamp, status == 0, (w, x, y, z), (gx, gy, gz), (ax * g, ay * g, az * g))


class YostImuConfig(DriverConfig):
    port: str = Field(description="serial device path or pyserial URL")
    baudrate: int = Field(460800, gt=0, description="48 B at 750 Hz needs >= 460800 over RS232")
    rate_hz: float = Field(750.0, gt=0.0, le=1000.0)
    slots: list[int] = Field(default_factory=lambda: [yost.CMD_TARED_QUATERNION,
                                                      yost.CMD_CORRECTED_GYRO,
                                                      yost.CMD_CORRECTED_ACCEL])
    header_bits: int = Field(yost.HEADER_BITS_DEFAULT, ge=0, le=0x7F)
    reopen_after_s: float = Field(0.5, gt=0.0)
    query_timeout_s: float = Field(0.5, gt=0.0, description="one-shot answers at start-up")
    expected_serial: int | None = Field(None, ge=0, description="0xED must read this (None: any)")
    rx_max_bytes_per_poll: int = Field(1024, ge=64, le=1 << 16, description=(
        "bytes read per loop tick at most (~19 packets of 54 B; 750 Hz at 1 kHz is one); "
        "the rest waits in the port for the next tick"))


class YostImuDriver(StreamingDevice[ImuSample], Imu):
    Config = YostImuConfig
    config: YostImuConfig

    def __init__(self, name: str, config: YostImuConfig, context: DeviceContext) -> None:
        super().__init__(name, config, context)
        self.parser = _StreamParser(config.slots, config.header_bits)
        self._mapper = ClockMapper(window=int(config.rate_hz * 2))
        self._serial: serial.Serial | None = None
        self._seq = 0
        self._last_stamp_us: int | None = None
        self._unwrapped_us = 0
        self._jump: tuple[int, int] | None = None  # (stamp, run) of a forward jump not yet followed
        self.reopens = 0
        #: what the sensor reported at start: firmware, hardware family, serial number
        self.identity: dict[str, str] = {}
        self._fd: int | None = None  # the port's descriptor, read in the loop's poll
        self._reopener: threading.Thread | None = None
        self._stopping = threading.Event()

    def _open(self) -> None:
        port = open_serial(self.config.port, self.config.baudrate)
        try:
            self._configure(port)
        except BaseException:
            with contextlib.suppress(serial.SerialException, OSError):
                port.close()
            raise
        if self._in_loop:
            self._fd = self._nonblocking_fd(port)
        self._serial = port  # configured: only now may a receive path read it

    def _configure(self, port: serial.Serial) -> None:
        """Meet the sensor as its vendor's host library does, then set it up and read
        every setting back; refuse a device that answers otherwise."""
        cfg = self.config
        port.write(yost.stop_streaming())
        port.flush()
        self._drain_port(port)  # a stream left running by an earlier session
        firmware = self._query(port, yost.CMD_FIRMWARE_VERSION).decode("ascii", "replace")
        try:
            time.strptime(firmware[:9], "%d%b%Y")
        except ValueError:
            raise self._refuse(f"firmware version {firmware!r} is not a 3-Space 2.x date") from None
        hardware = self._query(port, yost.CMD_HARDWARE_VERSION).decode("ascii", "replace")
        if not hardware.startswith("TSS-"):
            raise self._refuse(f"hardware version {hardware!r} is not a 3-Space sensor")
        (serial_number,) = struct.unpack(">I", self._query(port, yost.CMD_SERIAL_NUMBER))
        if cfg.expected_serial is not None and serial_number != cfg.expected_serial:
            raise self._refuse(f"serial number {serial_number:08X}, expected {cfg.expected_serial:08X}")
        self.identity = {"firmware": firmware.strip(), "hardware": hardware[4:-8].strip(),
                         "serial": f"{serial_number:08X}"}
        interval_us = round(1e6 / cfg.rate_hz)
        for packet in (yost.set_header_bits(cfg.header_bits), yost.set_stream_slots(cfg.slots),
                       yost.set_stream_timing(interval_us)):
            port.write(packet)
        slots = list(cfg.slots) + [yost.EMPTY_SLOT] * (8 - len(cfg.slots))
        read_back = {
            "header bits": (struct.unpack(">I", self._query(port, yost.CMD_GET_HEADER_BITS))[0],
                            cfg.header_bits),
            "stream slots": (list(self._query(port, yost.CMD_GET_STREAM_SLOTS)), slots),
            "stream timing": (struct.unpack(">III", self._query(port, yost.CMD_GET_STREAM_TIMING)),
                              (interval_us, yost.STREAM_FOREVER, 0)),
        }
        for what, (got, want) in read_back.items():
            if got != want:
                raise self._refuse(f"{what} read back as {got}, set to {want}")
        self.parser.expect_ack(1)  # start_streaming is sent with a response header
        port.write(yost.start_streaming())
        port.flush()

    def _refuse(self, what: str) -> DeviceOpenError:
        return DeviceOpenError(f"imu '{self.name}' on {self.config.port}: {what}; not started")

    def _query(self, port: serial.Serial, command: int) -> bytes:
        """A one-shot read without header (0xF7): exactly the command's answer length."""
        n = yost.RESPONSE_LENGTH[command]
        port.write(yost.query(command))
        port.flush()
        answer = b""
        deadline = time.monotonic() + self.config.query_timeout_s
        while len(answer) < n and time.monotonic() < deadline:
            answer += port.read(n - len(answer))
        if len(answer) != n:
            raise self._refuse(f"command 0x{command:02X} answered {len(answer)} of {n} bytes "
                               f"within {self.config.query_timeout_s} s")
        return bytes(answer)

    @staticmethod
    def _drain_port(port: serial.Serial, quiet_s: float = 0.03) -> None:
        """Read until the line has been quiet for ``quiet_s`` (at most 1 s)."""
        deadline = time.monotonic() + 1.0
        last = time.monotonic()
        while time.monotonic() < deadline and time.monotonic() - last < quiet_s:
            if port.read(4096):
                last = time.monotonic()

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
        self._try_reopen()

    def _try_reopen(self) -> bool:
        try:
            self._open()
        except (HalError, serial.SerialException, OSError) as exc:
            log.debug("imu %s: reopen failed: %s", self.name, exc)
            self._serial = None
            return False
        self.reopens += 1
        return True

    # --- the loop's receive path ----------------------------------------------------
    def _enter_loop(self) -> None:
        self._fd = self._nonblocking_fd(self._serial)

    def _nonblocking_fd(self, port: serial.Serial | None) -> int | None:
        if port is None:
            return None
        try:
            fd = port.fileno()
        except (AttributeError, OSError, ValueError, serial.SerialException):
            return None  # URL ports without a descriptor: read through pyserial
        os.set_blocking(fd, False)
        return fd

    def _drain(self, now_s: float) -> None:
        port = self._serial
        if port is None:
            self._start_reopener()
            return
        limit = self.config.rx_max_bytes_per_poll
        try:
            fd = self._fd
            if fd is not None:
                chunk = os.read(fd, limit)
                if not chunk:
                    raise serial.SerialException("port closed (end of file)")
            else:
                waiting = port.in_waiting
                chunk = bytes(port.read(min(waiting, limit))) if waiting else b""
        except BlockingIOError:
            return
        except (serial.SerialException, OSError) as exc:
            log.warning("imu %s: serial error %s; reopening", self.name, exc)
            self._close_quietly()
            self._start_reopener()
            return
        if len(chunk) == limit:
            self.deferred_polls += 1  # maybe more waiting: next tick
        if chunk:
            # in the port by the tick's time: stamped with it (ages are never negative)
            self.handle_bytes(chunk, now_s)

    def _start_reopener(self) -> None:
        """Reopen on a one-shot thread (the start-up queries take up to seconds); the
        loop's poll reads nothing meanwhile (the IMU goes stale, as it should)."""
        if self._reopener is not None and self._reopener.is_alive():
            return
        self._stopping.clear()
        self._reopener = threading.Thread(target=self._reopen_in_background,
                                          name=f"{self.kind}-reopen-{self.name}", daemon=True)
        self._reopener.start()

    def _reopen_in_background(self) -> None:
        while not self._stopping.wait(self.config.reopen_after_s):
            if self._try_reopen():
                return

    def stop(self) -> None:
        self._stopping.set()
        reopener, self._reopener = self._reopener, None
        if reopener is not None:
            reopener.join(2.0 + self.config.query_timeout_s * 8)
        super().stop()
        self._fd = None

    def _close_quietly(self) -> None:
        self._fd = None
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
        q, gyro, accel = raw.quat_wxyz, raw.gyro_rad_s, raw.accel_m_s2
        # All ten finite iff their sum is: they are float32 values (<= 3.4e38, x g for the
        # accel) as doubles, so a sum of ten cannot overflow; inf or NaN makes it non-finite.
        if not math.isfinite(q[0] + q[1] + q[2] + q[3] + gyro[0] + gyro[1] + gyro[2]
                             + accel[0] + accel[1] + accel[2]) or not _plausible(raw):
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
        sample = ImuSample(np.array(q), np.array(gyro), np.array(accel), SampleMeta(t_sample, t_rx_s, self._seq, health, reason))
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
        if step > _MAX_STEP_US:
            # One packet whose stamp passed the 8-bit checksum corrupted (1 in 256) would
            # otherwise make every genuine packet "older" for up to 35 min: follow a jump
            # only once _JUMP_RUN packets continue from it.
            jump = self._jump
            run = jump[1] + 1 if jump is not None and 0 < (stamp_us - jump[0]) % _WRAP_US <= _MAX_STEP_US else 1
            self._jump = (stamp_us, run)
            if run < _JUMP_RUN:
                self._last_stamp_us = last
                return None
        self._jump = None
        self._unwrapped_us += step
        return self._unwrapped_us
