"""Yost 3-Space emulator on the master side of a pseudo-terminal (or behind a
TCP listener on 127.0.0.1: :class:`hal.transports.stream_link.ServerLink`).

Parses command packets of the 2.x wired protocol, framed by each command's
parameter length from the protocol's command table (bad checksums ignored, as
the device does). Answers the identity and version queries (0xDF firmware,
0xE6 hardware, 0xED serial), one-shot reads (tared / untared quaternion, tared
Euler angles, corrected gyro / accel / compass and all corrected, temperature,
confidence, the stream batch 0x54), tare (0x60 current, 0x61 quaternion, 0x80
read back), settings and their read-backs (header bits 0xDD/0xDE, stream slots
0x50/0x51, timing 0x52/0x53 with interval, duration and start delay, baud
0xE7/0xE8, timestamp 0x5F, commit 0xE1, software reset 0xE2). With 0xF9 every
answer has a response header; a command it does not implement (raw sensor
data, calibration, filter settings, LEDs, HID modes) is answered with the
failure flag and no data, or with silence after 0xF7 - never with data it does
not have. It streams the world's IMU readings at the set
interval on absolute deadlines of a :class:`DeviceClock` (the emulator
process's shared one, or a private one). Commands are read by a thread that
blocks in ``select``. Faults: frame kinds on each stream packet (corruption flips a bit:
the driver must resynchronise), ``device_fault`` sets the header failure
byte, ``disconnect`` goes silent, ``stale`` repeats the last packet.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from typing import Any

from hal.codecs import yost
from hal.emulators.clock import DeviceClock, PeriodicTask
from hal.faults import FaultChannel, FaultKind, FaultPlan, FaultyLink
from hal.interfaces import WorldSensors
from hal.transports.receiver import ReceiverThread
from hal.transports.stream_link import LinkKind, ServerLink

log = logging.getLogger(__name__)
#: 0xDF firmware version (a date the 2.x host libraries parse as %d%b%Y, then 3 chars) and
#: 0xE6 hardware version ("TSS-", family padded to 20, revision in the last 8) [verify]
FIRMWARE = "08Aug2013A00"
HARDWARE = "TSS-" + "USB".ljust(20) + "Rev 2.0 "


def _quat_mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _tared(tare_wxyz: tuple[float, float, float, float],
           quat_wxyz: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """The orientation relative to the tare orientation: conj(tare) * q."""
    w, x, y, z = tare_wxyz
    return _quat_mul((w, -x, -y, -z), quat_wxyz)


def _euler_yxz(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """(pitch about x, yaw about y, roll about z) of a quaternion, YXZ decomposition
    (the sensor's default order) [verify]."""
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * x - y * z))))
    yaw = math.atan2(2.0 * (w * y + x * z), 1.0 - 2.0 * (x * x + y * y))
    roll = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (x * x + z * z))
    return pitch, yaw, roll


class YostEmulator:
    def __init__(self, world: WorldSensors, faults: FaultChannel | None = None,
                 link: LinkKind = "pty", clock: DeviceClock | None = None,
                 align_world_s: float | None = None, serial_number: int = 0x0012ABCD,
                 firmware: str = FIRMWARE, hardware: str = HARDWARE) -> None:
        """``clock``: the shared device clock (the stream task is added to it and the
        caller starts it); without one the emulator runs a private clock.
        ``align_world_s``: a world instant just after one of the world's IMU samples."""
        self.world = world
        self.wire = ServerLink(link)
        self.faults = faults or FaultPlan().channel("imu")
        self.link = self._link = FaultyLink(self.faults, self._write)
        self.firmware = firmware
        self.hardware = hardware
        self.serial_number = serial_number
        self.update_interval_us = round(1e6 / 750.0)
        self._defaults()
        self._rx = bytearray()
        self._write_lock = threading.Lock()
        self._reader = ReceiverThread("yost-emulator", self._read_step)
        self._t0 = time.monotonic()
        self._last_packet: bytes | None = None
        self._last_number = -1
        self.packets_sent = 0
        self.repeats_skipped = 0  # deadlines at which the world had no new sample
        self.commands: list[int] = []
        self.failures = 0
        self._own_clock = clock is None
        self.clock = clock or DeviceClock()
        self._task: PeriodicTask = self.clock.every("imu", self._period_s(), self._on_deadline,
                                                    align_world_s)

    def _defaults(self) -> None:
        """Power-on settings (also after a software reset): no header, no slots, timing
        interval 0 (every filter update), forever, no delay [verify against a sensor]."""
        self.header_bits = 0
        self.slot_bytes = [yost.EMPTY_SLOT] * 8
        self.interval_us = 0
        self.duration_us = yost.STREAM_FOREVER
        self.delay_us = 0
        self.streaming = False
        self._stream_from_s = 0.0
        self._stream_until_s = math.inf
        self.tare_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
        self.baudrate = 115200

    @property
    def port(self) -> str:
        """What the driver opens: the pty's slave path or ``socket://127.0.0.1:<port>``."""
        return self.wire.address

    def start(self) -> None:
        if not self._reader.running:
            self._reader.start()
            if self._own_clock:
                self.clock.start()

    def stop(self) -> None:
        self._reader.request_stop()
        if self._own_clock:
            self.clock.stop()
        self._reader.stop()
        self.streaming = False
        self.wire.close()

    def _write(self, data: bytes) -> None:
        try:
            with self._write_lock:  # stream packets and command answers never interleave
                self.wire.write(data)
        except OSError as exc:  # port closed
            log.debug("yost emulator write: %s", exc)

    def _timestamp_us(self) -> int:
        return int((time.monotonic() - self._t0) * 1e6) & 0xFFFFFFFF

    def _read_step(self) -> None:
        """Command reader: blocks in the kernel until the driver writes."""
        if self.wire.wait(0.05):
            self._read_commands()

    def _on_deadline(self) -> None:
        if not self.streaming or self._reader.stopping:
            return
        now = time.monotonic()
        if now < self._stream_from_s:
            return  # the start delay of the streaming timing
        if now >= self._stream_until_s:
            self.streaming = False  # the duration has elapsed
            return
        self._stream_once()

    def _read_commands(self) -> None:
        try:
            self._rx += self.wire.read()
        except OSError:
            self._reader.wait(0.01)
            return
        for packet in yost.parse_commands(self._rx):
            self._execute(packet)

    def _execute(self, packet: yost.CommandPacket) -> None:
        """Answer as the device does: with 0xF9 a response header (success or failure
        flag) and the data; with 0xF7 the bare data, or nothing for a command without
        an answer, or nothing when the command failed."""
        self.commands.append(packet.command)
        cmd = packet.command
        try:
            data = self._answer(cmd, packet.params)
            ok = data is not None
        except (struct.error, ValueError):
            data, ok = None, False
        if cmd == yost.CMD_SOFTWARE_RESET and ok:
            return  # the device restarts: no answer
        if packet.response_header:
            self._write(yost.response_packet(self.header_bits, data or b"", cmd,
                                             self._timestamp_us(), success=ok))
        elif data:
            self._write(data)
        if not ok:
            self.failures += 1

    def _answer(self, cmd: int, params: bytes) -> bytes | None:
        """The data of a command's answer (b"" for a set command), None for failure."""
        if cmd in self._READS:
            return self._read_data(cmd)
        if cmd == yost.CMD_SET_HEADER_BITS:
            (self.header_bits,) = struct.unpack(">I", params)
        elif cmd == yost.CMD_GET_HEADER_BITS:
            return struct.pack(">I", self.header_bits)
        elif cmd == yost.CMD_SET_STREAM_SLOTS:
            slots = list(params)
            if any(s != yost.EMPTY_SLOT and s not in self._READS for s in slots):
                return None  # not a streamable command
            self.slot_bytes = slots
        elif cmd == yost.CMD_GET_STREAM_SLOTS:
            return bytes(self.slot_bytes)
        elif cmd == yost.CMD_SET_STREAM_TIMING:
            interval, self.duration_us, self.delay_us = struct.unpack(">III", params)
            self.interval_us = interval
            self.clock.retime(self._task, self._period_s())
        elif cmd == yost.CMD_GET_STREAM_TIMING:
            return struct.pack(">III", self.interval_us, self.duration_us, self.delay_us)
        elif cmd == yost.CMD_GET_STREAM_BATCH:
            return self._stream_data()
        elif cmd == yost.CMD_START_STREAMING:
            now = time.monotonic()
            self._stream_from_s = now + self.delay_us * 1e-6
            self._stream_until_s = (math.inf if self.duration_us == yost.STREAM_FOREVER
                                    else self._stream_from_s + self.duration_us * 1e-6)
            self.streaming = True
        elif cmd == yost.CMD_STOP_STREAMING:
            self.streaming = False
        elif cmd == yost.CMD_UPDATE_TIMESTAMP:
            (stamp,) = struct.unpack(">I", params)
            self._t0 = time.monotonic() - stamp * 1e-6
        elif cmd == yost.CMD_TARE_CURRENT:
            self.tare_wxyz = self._world_quat()
        elif cmd == yost.CMD_TARE_QUATERNION:
            x, y, z, w = struct.unpack(">4f", params)
            norm = math.sqrt(w * w + x * x + y * y + z * z)
            if not norm > 0.0:
                return None
            self.tare_wxyz = (w / norm, x / norm, y / norm, z / norm)
        elif cmd == yost.CMD_GET_TARE_QUATERNION:
            w, x, y, z = self.tare_wxyz
            return struct.pack(">4f", x, y, z, w)
        elif cmd == yost.CMD_FIRMWARE_VERSION:
            return self.firmware.encode("ascii")[:12].ljust(12)
        elif cmd == yost.CMD_HARDWARE_VERSION:
            return self.hardware.encode("ascii")[:32].ljust(32)
        elif cmd == yost.CMD_SERIAL_NUMBER:
            return struct.pack(">I", self.serial_number)
        elif cmd == yost.CMD_SET_BAUD:
            (self.baudrate,) = struct.unpack(">I", params)
        elif cmd == yost.CMD_GET_BAUD:
            return struct.pack(">I", self.baudrate)
        elif cmd == yost.CMD_COMMIT_SETTINGS:
            pass
        elif cmd == yost.CMD_SOFTWARE_RESET:
            self._defaults()
            self.clock.retime(self._task, self._period_s())
        else:
            return None  # a command this emulator does not implement: failure, never fake data
        return b""

    #: Read commands answered (and streamable) with the world's data.
    _READS = frozenset({yost.CMD_TARED_QUATERNION, yost.CMD_TARED_EULER,
                        yost.CMD_UNTARED_QUATERNION, yost.CMD_ALL_CORRECTED,
                        yost.CMD_CORRECTED_GYRO, yost.CMD_CORRECTED_ACCEL,
                        yost.CMD_CORRECTED_COMPASS, yost.CMD_TEMPERATURE_C, yost.CMD_CONFIDENCE})

    def _period_s(self) -> float:
        # interval 0: every filter update, taken as the world's IMU rate [verify]
        interval = self.interval_us or self.update_interval_us
        return max(interval, 500) * 1e-6

    def _world_quat(self) -> tuple[float, float, float, float]:
        _n, _t, quat, _gyro, _accel = self.world.imu_reading()
        w, x, y, z = (float(v) for v in quat)
        return w, x, y, z

    def _read_data(self, cmd: int, reading: tuple[Any, ...] | None = None) -> bytes:
        _n, _t, quat, gyro, accel = reading if reading is not None else self.world.imu_reading()
        accel_g = [float(a) / yost.STANDARD_GRAVITY for a in accel]
        gyro_l = [float(g) for g in gyro]
        if cmd == yost.CMD_UNTARED_QUATERNION:
            w, x, y, z = (float(v) for v in quat)
            return struct.pack(">4f", x, y, z, w)  # the device sends x, y, z, w
        if cmd in (yost.CMD_TARED_QUATERNION, yost.CMD_TARED_EULER):
            w, x, y, z = _tared(self.tare_wxyz, tuple(float(v) for v in quat))  # type: ignore[arg-type]
            if cmd == yost.CMD_TARED_QUATERNION:
                return struct.pack(">4f", x, y, z, w)
            return struct.pack(">3f", *_euler_yxz(w, x, y, z))
        if cmd == yost.CMD_CORRECTED_GYRO:
            return struct.pack(">3f", *gyro_l)
        if cmd == yost.CMD_CORRECTED_ACCEL:
            return struct.pack(">3f", *accel_g)
        if cmd == yost.CMD_CORRECTED_COMPASS:
            return struct.pack(">3f", 0.0, 0.0, 0.0)  # no magnetometer model
        if cmd == yost.CMD_ALL_CORRECTED:
            return struct.pack(">9f", *gyro_l, *accel_g, 0.0, 0.0, 0.0)
        if cmd == yost.CMD_TEMPERATURE_C:
            return struct.pack(">f", 25.0)
        if cmd == yost.CMD_CONFIDENCE:
            return struct.pack(">f", 1.0)
        raise ValueError(f"command 0x{cmd:02X} is not a read")

    def _stream_data(self, reading: tuple[Any, ...] | None = None) -> bytes:
        return b"".join(self._read_data(s, reading) for s in self.slots)

    @property
    def slots(self) -> list[int]:
        return [s for s in self.slot_bytes if s != yost.EMPTY_SLOT]

    def _stream_once(self) -> None:
        self._link.flush()
        states = self.faults.states()
        if FaultKind.DISCONNECT in states:
            return
        if FaultKind.STALE in states and self._last_packet is not None:
            self._link.send(self._last_packet)
            return
        reading = self.world.imu_reading()
        number, t_sample_s = reading[0], reading[1]
        if number == self._last_number:
            self.repeats_skipped += 1  # the world has not sampled since: nothing new to send
            return
        self._last_number = number
        age_us = int(max(self.world.now_s() - t_sample_s, 0.0) * 1e6)
        data = self._stream_data(reading)
        stamp = (self._timestamp_us() - age_us) & 0xFFFFFFFF
        packet = yost.response_packet(self.header_bits, data, yost.STREAM_ECHO, stamp,
                                      success=FaultKind.DEVICE_FAULT not in states)
        self._last_packet = packet
        self._link.send(packet)
        self.packets_sent += 1
