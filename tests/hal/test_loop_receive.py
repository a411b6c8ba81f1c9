"""Receive in the loop's thread: bounded, non-blocking drains of real transports.

Once :meth:`HardwareLayer.start` has called ``enter_loop()``, every driver receives in
``poll()``: python-can's virtual bus and our SLCAN bus over a real pseudo-terminal (CAN),
a real UDP socket on 127.0.0.1 (insole), and the emulator process's pipe in the
service's ``step()``. Each poll does at most a bounded amount of work; a burst larger
than the bound is delivered over the next polls without loss, and a corrupt frame in a
drained batch is counted and skipped while the rest is delivered. The counts here do
not depend on timing: every burst is in the kernel's buffer before the first poll.
"""

from __future__ import annotations

import fcntl
import itertools
import math
import os
import random
import socket
import struct
import termios
import threading
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest

import hal
from framework.config.loader import load_config
from framework.scheduler import apply_realtime_settings, restore_realtime_state, save_realtime_state
from framework.services import ServiceSet
from framework.signals import JointCommand
from hal.codecs import insole_udp as insl
from hal.codecs import slcan as codec
from hal.drivers.base import DeviceContext
from hal.drivers.insole_udp import InsoleUdpDriver
from hal.emulators.world import LockedWorld
from hal.transports.can_bus import CanBusConfig, SharedCanBus, open_bus
from hal.transports.serial_port import PtyPair, open_pty_pair
from hal.transports.slcan import SlcanBus, SlcanParser
from tests.hal.conftest import wait_until

_channels = itertools.count()
ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]


# --- UDP: the insole driver -----------------------------------------------------------------

def _insole_datagram(seq: int) -> bytes:
    now = time.time_ns()
    return insl.encode(insl.InsolePacket(seq, now, now, insl.FLAG_CLOCK_SYNCED, np.full(101, 10.0),
                                         50.0, 0.5, 0.01, 0.0))


@pytest.fixture
def insole() -> Iterator[tuple[InsoleUdpDriver, socket.socket]]:
    driver = InsoleUdpDriver.from_config("insole", {"port": 0, "rx_max_per_poll": 4},
                                         DeviceContext(stale_after_s=1.0))
    driver.start()
    driver.enter_loop()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield driver, sender
    sender.close()
    driver.stop()


def test_insole_enter_loop_stops_its_receiver_thread() -> None:
    driver = InsoleUdpDriver.from_config("insole", {"port": 0}, DeviceContext())
    driver.start()
    try:
        assert "insole-rx-insole" in {t.name for t in threading.enumerate()}
        driver.enter_loop()
        assert "insole-rx-insole" not in {t.name for t in threading.enumerate()}
        assert driver._sock is not None and driver._sock.gettimeout() == 0.0  # non-blocking
        t = time.perf_counter()
        driver.poll(1.0)  # nothing there: returns, does not wait for a datagram
        assert driver.stats.received == 0 and time.perf_counter() - t < 0.05
    finally:
        driver.stop()


def test_insole_burst_beyond_the_bound_arrives_over_the_next_polls(
        insole: tuple[InsoleUdpDriver, socket.socket]) -> None:
    driver, sender = insole
    for seq in range(1, 11):  # on loopback, in the receive queue when sendto returns
        sender.sendto(_insole_datagram(seq), ("127.0.0.1", driver.port))
    counts = []
    for k in range(5):
        driver.poll(10.0 + k * 0.001)
        counts.append(driver.stats.received)
    assert counts == [4, 8, 10, 10, 10]  # 4 per tick, the rest the next ticks
    assert driver.deferred_polls == 2
    frame = driver.latest()
    assert frame is not None and frame.meta.seq == 10
    assert driver.stats.lost == 0 and driver.stats.dropped == 0 and driver.stats.errors == 0
    # stamped with the tick's time: never after the tick that read it
    assert frame.meta.t_receive_s == pytest.approx(10.002) and frame.meta.t_sample_s <= 10.002


def test_insole_corrupt_datagram_in_a_batch_is_counted_and_skipped(
        insole: tuple[InsoleUdpDriver, socket.socket]) -> None:
    driver, sender = insole
    bad = bytearray(_insole_datagram(99))
    bad[40] ^= 0xFF  # a flipped byte: the CRC no longer matches
    batch = [_insole_datagram(1), _insole_datagram(2), bytes(bad), _insole_datagram(3)]
    for datagram in batch:
        sender.sendto(datagram, ("127.0.0.1", driver.port))
    driver.poll(5.0)  # one poll drains all four (bound 4)
    assert driver.stats.received == 3 and driver.stats.errors == 1
    assert driver.rejected["codec"] == 1 and driver.stats.lost == 0
    frame = driver.latest()
    assert frame is not None and frame.meta.seq == 3
    assert driver.health(5.0).errors == 1


# --- CAN: python-can's virtual bus -----------------------------------------------------------

def _polled_bus(config: CanBusConfig) -> SharedCanBus:
    shared = SharedCanBus(config, open_bus(config))
    assert not shared.polled
    shared.stop_notifier()  # as enter_loop() does
    assert shared.polled and not any(t.name.startswith("Notifier for bus") and config.channel in t.name
                                     for t in threading.enumerate())
    return shared


def test_virtual_bus_burst_arrives_over_the_next_polls_in_order() -> None:
    channel = f"loop-rx-{next(_channels)}"
    shared = _polled_bus(CanBusConfig(interface="virtual", channel=channel, max_frames_per_poll=8))
    wire = can.Bus(interface="virtual", channel=channel)
    heard: list[tuple[int, bytes]] = []
    shared.subscribe(0x181, lambda i, data, _t: heard.append((i, data)))
    try:
        for i in range(20):  # the virtual bus queues them at the receiver on send
            wire.send(can.Message(arbitration_id=0x181, data=bytes([i]), is_extended_id=False))
        per_poll = [shared.poll(float(k)) for k in range(5)]
        assert per_poll == [8, 8, 4, 0, 0]
        assert heard == [(0x181, bytes([i])) for i in range(20)]  # none lost, in order
        assert shared.deferred_polls == 2 and shared.polled_frames == 20
        assert shared.poll(4.0) == 0  # a second poll in the same tick does nothing
    finally:
        wire.shutdown()
        shared.close()


# --- CAN: our SLCAN bus over a real pseudo-terminal -------------------------------------------

@pytest.fixture
def slcan_pty() -> Iterator[tuple[PtyPair, SlcanBus, SharedCanBus]]:
    pty = open_pty_pair()
    config = CanBusConfig(interface="slcan_chunked", channel=pty.slave_path, max_frames_per_poll=8)
    shared = _polled_bus(config)
    bus = shared.bus
    assert isinstance(bus, SlcanBus)
    yield pty, bus, shared
    shared.close()
    pty.close()


def _readable_bytes(fd: int) -> int:
    return int(struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0])


def _write_burst(pty: PtyPair, bus: SlcanBus, lines: bytes) -> None:
    os.read(pty.master_fd, 4096)  # the bus's open commands (C, S8, O)
    os.write(pty.master_fd, lines)
    # the pty hands bytes over on a kernel workqueue: wait until all are readable
    assert wait_until(lambda: _readable_bytes(bus.fileno()) == len(lines))


def test_slcan_burst_arrives_over_the_next_polls_without_loss(
        slcan_pty: tuple[PtyPair, SlcanBus, SharedCanBus]) -> None:
    pty, bus, shared = slcan_pty
    heard: list[tuple[int, bytes]] = []
    for can_id in (0x181, 0x281):
        shared.subscribe(can_id, lambda i, data, _t: heard.append((i, data)))
    sent = [(0x181 if i % 2 else 0x281, i.to_bytes(4, "little")) for i in range(20)]
    _write_burst(pty, bus, b"".join(codec.encode_frame(i, d) for i, d in sent))
    per_poll = [shared.poll(float(k)) for k in range(4)]
    assert per_poll == [8, 8, 4, 0]
    assert heard == sent
    assert shared.deferred_polls == 2 and bus.rx_backlog == 0
    assert bus.parser.frames == 20 and bus.parser.rejected == 0


def test_slcan_corrupt_line_in_a_batch_is_counted_and_skipped(
        slcan_pty: tuple[PtyPair, SlcanBus, SharedCanBus]) -> None:
    pty, bus, shared = slcan_pty
    heard: list[tuple[int, bytes]] = []
    shared.subscribe(0x181, lambda i, data, _t: heard.append((i, data)))
    good = [codec.encode_frame(0x181, bytes([i, i])) for i in range(5)]
    corrupt = b"t1813AABB\r"  # DLC 3 with two data bytes
    _write_burst(pty, bus, b"".join(good[:2]) + corrupt + b"".join(good[2:]))
    assert shared.poll(1.0) == 5  # one poll, under the bound: the corrupt line skipped
    assert heard == [(0x181, bytes([i, i])) for i in range(5)]
    assert bus.parser.rejected == 1 and bus.parser.frames == 5


def test_fast_slcan_decode_agrees_with_the_codec() -> None:
    """feed_standard (the loop's path) vs the codec's feed, on frames, commands, acks,
    bells and garbage in random chunkings: the same standard frames and counters."""
    rng = random.Random(13)
    pieces = []
    for _ in range(400):
        kind = rng.random()
        if kind < 0.6:
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
            pieces.append(codec.encode_frame(rng.randrange(0x800), data))
        elif kind < 0.7:
            pieces.append(codec.encode_frame(rng.randrange(1 << 29), b"\x01", extended=True))
        elif kind < 0.75:
            pieces.append(codec.encode_frame(0x123, remote=True, dlc=rng.randrange(9)))
        elif kind < 0.85:
            pieces.append(rng.choice([b"\r", b"z\r", b"Z\r", b"\x07", b"t12\r", b"t1234567\r",
                                      b"t8001AA\r", b"tXYZ0\r", b"t1232zz\r"]))
        else:
            pieces.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60))))
    stream = b"".join(pieces)
    cuts = sorted(rng.sample(range(1, len(stream)), 300))
    chunks = [stream[a:b] for a, b in itertools.pairwise([0, *cuts, len(stream)])]
    slow, fast, regex = codec.SlcanStreamParser(), SlcanParser(), SlcanParser()
    expected: list[tuple[int, bytes]] = []
    got: list[tuple[int, bytes]] = []
    got_regex: list[tuple[int, bytes]] = []
    for chunk in chunks:
        expected += [(f.can_id, f.data) for f in slow.feed(chunk) if not (f.extended or f.remote)]
        got += fast.feed_standard(chunk)  # the compiled scanner
        got_regex += regex.feed_standard_reference(chunk)
        assert bytes(fast._buffer) == bytes(regex._buffer)  # the same partial line kept
    assert got == expected == got_regex and len(got) > 150
    for parser in (fast, regex):
        assert (parser.frames, parser.acks, parser.errors, parser.rejected) == (
            slow.frames, slow.acks, slow.errors, slow.rejected)
        assert parser.ignored == slow.frames - len(expected) > 0


def test_compiled_slcan_scan_on_hostile_lines() -> None:
    """Each line kind the scanner must refuse or take, alone and in one chunk: lower-case
    hex, the largest identifier and DLC, DLC / length mismatches, a non-hex digit in the
    data, an identifier digit above 7, bells inside and after lines, a line over
    MAX_LINE, an unterminated tail kept for the next chunk."""
    lines = [b"t7FF811223344556677aa\r", b"t0000\r", b"t1232abcd\r", b"t1232abc\r",
             b"t1232abcde\r", b"t12320bcg\r", b"t8000\r", b"t12391122334455667788\r",
             b"T123456781AA\r", b"r1232\r", b"\x07", b"t12\x07", b"z\r", b"\r",
             b"x" * 40 + b"\r", b"t1231", b"10\r"]
    for chunking in ([b"".join(lines)], lines):
        fast, regex = SlcanParser(), SlcanParser()
        got = [f for chunk in chunking for f in fast.feed_standard(chunk)]
        want = [f for chunk in chunking for f in regex.feed_standard_reference(chunk)]
        assert got == want == [(0x7FF, bytes.fromhex("11223344556677aa")), (0x000, b""),
                               (0x123, b"\xab\xcd"), (0x123, b"\x10")]
        assert (fast.frames, fast.acks, fast.errors, fast.rejected, fast.ignored) == (
            regex.frames, regex.acks, regex.errors, regex.rejected, regex.ignored)
        assert (fast.errors, fast.acks, fast.ignored) == (2, 2, 2)
    tail = SlcanParser()
    assert tail.feed_standard(b"t12") == [] and tail.feed_standard(b"31FF\r") == [(0x123, b"\xff")]
    long = SlcanParser()
    assert long.feed_standard(b"t" * 40) == [] and long.rejected == 1 and not long._buffer


def test_fast_yost_decode_agrees_with_the_codec() -> None:
    """The IMU driver's one-struct decode of the default stream vs the codec's parser, over
    packets with failures, flipped bits and stray bytes in random chunkings."""
    from hal.codecs import yost
    from hal.drivers.yost_imu import _StreamParser

    rng = random.Random(3)
    slots = [yost.CMD_TARED_QUATERNION, yost.CMD_CORRECTED_GYRO, yost.CMD_CORRECTED_ACCEL]
    stream = b""
    for _ in range(300):
        data = yost.encode_stream_data(slots, [rng.uniform(-1, 1) for _ in range(4)],
                                       [rng.uniform(-5, 5) for _ in range(3)],
                                       [rng.uniform(-20, 20) for _ in range(3)])
        packet = bytearray(yost.response_packet(yost.HEADER_BITS_DEFAULT, data, yost.STREAM_ECHO,
                                                rng.randrange(1 << 32), success=rng.random() > 0.1))
        if rng.random() < 0.1:
            packet[rng.randrange(len(packet))] ^= 0x10
        if rng.random() < 0.05:
            packet += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 9)))
        stream += packet
    codec_parser, fast = yost.StreamParser(slots), _StreamParser(slots, yost.HEADER_BITS_DEFAULT)
    assert fast._fast
    expected: list[yost.StreamSample] = []
    got: list[yost.StreamSample] = []
    pos = 0
    while pos < len(stream):
        n = rng.randrange(1, 200)
        expected += codec_parser.feed(stream[pos:pos + n])
        got += fast.feed(stream[pos:pos + n])
        pos += n
    assert got == expected and len(got) > 250
    assert (fast.resyncs, fast.skipped_bytes) == (codec_parser.resyncs, codec_parser.skipped_bytes) != (0, 0)
    assert not _StreamParser(slots[:2], yost.HEADER_BITS_DEFAULT)._fast  # other slots: the codec


# --- Yost over TCP: a lost port in the loop is reopened off the loop's thread -------------------

def test_imu_reopens_on_a_one_shot_thread_when_the_port_drops(world: LockedWorld) -> None:
    from hal.drivers.yost_imu import YostImuDriver
    from hal.emulators.yost import YostEmulator
    from hal.faults import FaultPlan

    emulator = YostEmulator(world, FaultPlan().channel("imu"), "tcp")
    emulator.start()
    driver = YostImuDriver.from_config("imu", {"port": emulator.port, "rate_hz": 750.0,
                                               "reopen_after_s": 0.05}, DeviceContext(stale_after_s=1.0))
    driver.start()
    driver.enter_loop()
    clock = itertools.count()

    def poll() -> None:
        driver.poll(next(clock) * 0.001)

    try:
        assert "imu-rx-imu" not in {t.name for t in threading.enumerate()}
        assert wait_until(lambda: (poll(), driver.stats.received >= 50)[1])
        emulator.wire._drop_client()  # the adapter goes away (USB unplugged, bridge restarted)
        assert wait_until(lambda: (poll(), driver.reopens == 1)[1], 10.0)
        received = driver.stats.received
        # streaming again, received in poll(); the reopening thread is gone
        assert wait_until(lambda: (poll(), driver.stats.received >= received + 50)[1], 10.0)
        assert wait_until(lambda: "imu-reopen-imu" not in {t.name for t in threading.enumerate()})
        assert emulator.wire.clients == 2 and driver.receive_failures == 0
    finally:
        driver.stop()
        emulator.stop()


# --- the emulated HAL: no device receiver threads in the loop's process -------------------------

@pytest.mark.slow
def test_emulated_hal_receives_without_threads_once_started() -> None:
    config = load_config(ROOT / "configs/emulated_rubber_floor.yaml", ["scheduler.rate_hz=500"])
    before = {t.ident for t in threading.enumerate()}
    services = ServiceSet()
    layer = hal.open(config, services)
    saved = save_realtime_state()
    apply_realtime_settings(config.scheduler.rt)  # as the loop (the child runs SCHED_FIFO)
    services.start()
    layer.start()
    try:
        period = 1.0 / config.scheduler.rate_hz
        t0 = time.perf_counter() + period
        k = 0
        frame = None

        def tick() -> None:
            nonlocal k, frame
            while time.perf_counter() < t0 + k * period:
                time.sleep(0.0003)
            frame = layer.read(k * period)
            layer.write(JointCommand(k * period, {"knee": 0.0, "ankle": 0.0}))
            services.step((k + 1) * period)
            k += 1

        def new_threads() -> list[str]:
            return sorted(t.name for t in threading.enumerate() if t.ident not in before)

        # the canopen heartbeat bridge ends at the first write: then nothing is left
        assert wait_until(lambda: (tick(), not new_threads())[1], 10.0, step_s=0.0), new_threads()
        assert wait_until(lambda: (tick(), frame is not None and all(
            h.received >= 50 for h in frame.devices))[1], 30.0, step_s=0.0), frame
        assert new_threads() == []  # still none, with every device streaming into poll()
        assert frame is not None and set(frame.joints) == {"knee", "ankle"}
        assert frame.load_cell is not None and frame.imu is not None and frame.insole is not None
        assert services.truth() is not None  # the child's reports, read in step()
    finally:
        layer.stop()
        services.stop()
        restore_realtime_state(saved)


def test_imu_refuses_a_non_finite_value_in_any_of_the_ten_places() -> None:
    """The IMU's one-sum finiteness check: NaN, +inf or -inf in any quaternion, gyro or
    accel component is a counted error and no sample; the largest float32 values are
    finite (and implausible: an error too); a plausible sample is published."""
    from hal.codecs import yost
    from hal.drivers.base import DeviceContext
    from hal.drivers.yost_imu import YostImuDriver

    driver = YostImuDriver.from_config("imu", {"port": "loop://"}, DeviceContext())
    good = [1.0, 0.0, 0.0, 0.0, 0.1, -0.2, 0.3, 0.0, 0.0, 9.8]
    stamp = 1000
    errors = 0
    for bad in (math.nan, math.inf, -math.inf, 3.4e38):
        for place in range(10):
            values = list(good)
            values[place] = bad
            stamp += 1000
            raw = yost.StreamSample(stamp, True, tuple(values[:4]), tuple(values[4:7]), tuple(values[7:]))
            assert driver._accept(raw, 1.0) is None
            errors += 1
            assert driver.stats.errors == errors and driver.stats.received == 0
    raw = yost.StreamSample(stamp + 1000, True, tuple(good[:4]), tuple(good[4:7]), tuple(good[7:]))
    sample = driver._accept(raw, 1.0)
    assert sample is not None and driver.stats.received == 1 and driver.stats.errors == errors
    assert sample.gyro_rad_s.tolist() == good[4:7] and sample.quat_wxyz.tolist() == good[:4]
