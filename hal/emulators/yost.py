"""Yost 3-Space emulator on the master side of a pseudo-terminal (or behind a
TCP listener on 127.0.0.1: :class:`hal.transports.stream_link.ServerLink`).

Parses command packets (bad checksums ignored, as the device does), keeps
stream slots, timing and header bits, answers with a response header when the
command came with 0xF9, and streams the world's IMU readings at the set
interval on absolute deadlines of a :class:`DeviceClock` (the emulator
process's shared one, or a private one). Commands are read by a thread that
blocks in ``select``. Faults: frame kinds on each stream packet (corruption flips a bit:
the driver must resynchronise), ``device_fault`` sets the header failure
byte, ``disconnect`` goes silent, ``stale`` repeats the last packet.
"""

from __future__ import annotations

import logging
import struct
import threading
import time

from hal.codecs import yost
from hal.emulators.clock import DeviceClock, PeriodicTask
from hal.faults import FaultChannel, FaultKind, FaultPlan, FaultyLink
from hal.interfaces import WorldSensors
from hal.transports.receiver import ReceiverThread
from hal.transports.stream_link import LinkKind, ServerLink

log = logging.getLogger(__name__)


class YostEmulator:
    def __init__(self, world: WorldSensors, faults: FaultChannel | None = None,
                 link: LinkKind = "pty", clock: DeviceClock | None = None,
                 align_world_s: float | None = None) -> None:
        """``clock``: the shared device clock (the stream task is added to it and the
        caller starts it); without one the emulator runs a private clock.
        ``align_world_s``: a world instant just after one of the world's IMU samples."""
        self.world = world
        self.wire = ServerLink(link)
        self.faults = faults or FaultPlan().channel("imu")
        self.link = self._link = FaultyLink(self.faults, self._write)
        self.header_bits = 0
        self.slots: list[int] = []
        self.interval_us = 10_000
        self.streaming = False
        self._rx = bytearray()
        self._write_lock = threading.Lock()
        self._reader = ReceiverThread("yost-emulator", self._read_step)
        self._t0 = time.monotonic()
        self._last_packet: bytes | None = None
        self._last_number = -1
        self.packets_sent = 0
        self.repeats_skipped = 0  # deadlines at which the world had no new sample
        self.commands: list[int] = []
        self._own_clock = clock is None
        self.clock = clock or DeviceClock()
        self._task: PeriodicTask = self.clock.every("imu", self.interval_us * 1e-6, self._on_deadline,
                                                    align_world_s)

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
        if self.streaming and not self._reader.stopping:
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
        self.commands.append(packet.command)
        cmd = packet.command
        if cmd == yost.CMD_SET_HEADER_BITS:
            (self.header_bits,) = struct.unpack(">I", packet.params)
        elif cmd == yost.CMD_SET_STREAM_SLOTS:
            self.slots = [s for s in packet.params if s != yost.EMPTY_SLOT]
        elif cmd == yost.CMD_SET_STREAM_TIMING:
            interval, _duration, _delay = struct.unpack(">III", packet.params)
            self.interval_us = max(interval, 500)
            self.clock.retime(self._task, self.interval_us * 1e-6)
        elif cmd == yost.CMD_START_STREAMING:
            self.streaming = True
        elif cmd == yost.CMD_STOP_STREAMING:
            self.streaming = False
        if packet.response_header:
            self._write(yost.response_packet(self.header_bits, b"", cmd, self._timestamp_us()))

    def _stream_once(self) -> None:
        self._link.flush()
        states = self.faults.states()
        if FaultKind.DISCONNECT in states:
            return
        if FaultKind.STALE in states and self._last_packet is not None:
            self._link.send(self._last_packet)
            return
        number, t_sample_s, quat, gyro, accel = self.world.imu_reading()
        if number == self._last_number:
            self.repeats_skipped += 1  # the world has not sampled since: nothing new to send
            return
        self._last_number = number
        age_us = int(max(self.world.now_s() - t_sample_s, 0.0) * 1e6)
        data = yost.encode_stream_data(self.slots, quat, gyro, accel)
        stamp = (self._timestamp_us() - age_us) & 0xFFFFFFFF
        packet = yost.response_packet(self.header_bits, data, yost.STREAM_ECHO, stamp,
                                      success=FaultKind.DEVICE_FAULT not in states)
        self._last_packet = packet
        self._link.send(packet)
        self.packets_sent += 1
