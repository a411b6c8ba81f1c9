"""Generated bad input at each driver's edge, over the real transport, to a running driver.

Each example sends a batch of bad frames (hypothesis, bounded and derandomised) and then
one good frame as a marker; the test waits (a condition, not a sleep) until the marker has
been published, then checks the invariants over every sample the driver published: each
one finite and within the device's physical range, the bad frames counted in
``DeviceHealth.errors``, nothing raised on the transport's thread, and the driver still
publishing. Transports: python-can's virtual bus (SRI, CANopen), the Yost emulator's
pseudo-terminal, UDP on 127.0.0.1.
"""

from __future__ import annotations

import itertools
import math
import struct
import time
from collections.abc import Iterator
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from framework.signals import ImuSample, InsoleFrame, JointState, Wrench
from hal.codecs import cia402, sri, yost
from hal.codecs import insole_udp as insl
from hal.drivers.base import DeviceContext
from hal.drivers.elmo import ElmoDrive
from hal.drivers.insole_udp import InsoleUdpDriver
from hal.drivers.sri_loadcell import SriLoadCellDriver
from hal.drivers.yost_imu import YostImuDriver
from hal.emulators.cia402_drive import Cia402DriveEmulator
from hal.emulators.world import LockedWorld
from hal.emulators.yost import YostEmulator
from hal.faults import FaultPlan
from hal.transports.can_bus import CanBusConfig
from tests.hal.conftest import world  # noqa: F401  (fixture)
from tests.hal.test_elmo_canopen import KNEE
from tests.waiting import wait_until

BOUNDED = settings(max_examples=12, deadline=None, derandomize=True, database=None,
                   suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
_channels = itertools.count()

#: floats as a corrupt or hostile frame may carry them
wild_floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                        st.sampled_from([math.nan, math.inf, -math.inf, 3.0e38, -3.0e38, 1e6]))


def _recording(device: Any) -> list[Any]:
    """Every sample the driver publishes (an observer: the real _publish still runs)."""
    seen: list[Any] = []
    publish = device._publish

    def observed(sample: Any, t_rx_s: float, t_sample_s: float) -> None:
        seen.append(sample)
        publish(sample, t_rx_s, t_sample_s)

    device._publish = observed
    return seen


# --- SRI load cell: CAN frames on the cell's ids ------------------------------------------

@pytest.fixture
def load_cell() -> Iterator[tuple[SriLoadCellDriver, can.BusABC, list[Wrench]]]:
    channel = f"robust-sri-{next(_channels)}"
    driver = SriLoadCellDriver.from_config("load_cell", {
        "can": {"interface": "virtual", "channel": channel}, "layout": "m8123b2", "mode": "stream",
        "request_id": 0x0F0, "data_id": 0x291}, DeviceContext(stale_after_s=1.0))
    seen = _recording(driver)
    driver.start()
    wire = can.Bus(interface="virtual", channel=channel)
    yield driver, wire, seen
    wire.shutdown()
    driver.stop()


sri_frames = st.lists(st.one_of(
    st.tuples(st.integers(0x291, 0x293), st.binary(max_size=8)),  # any payload, any length
    st.tuples(st.integers(0x291, 0x293), st.tuples(wild_floats, wild_floats).map(
        lambda v: struct.pack("<2f", *v)))), min_size=1, max_size=12)


@BOUNDED
@given(frames=sri_frames, marker=st.integers(1, 10_000))
def test_sri_can_frames(load_cell: tuple[SriLoadCellDriver, can.BusABC, list[Wrench]],
                        frames: list[tuple[int, bytes]], marker: int) -> None:
    driver, wire, seen = load_cell
    for can_id, data in frames:
        wire.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
    wire.send(can.Message(arbitration_id=0x291, data=b"", is_error_frame=True))  # ignored
    good = (float(marker), 2.0, 700.0, 1.0, 2.0, 3.0)
    for offset, payload in sri.encode_m8123b2(good):
        wire.send(can.Message(arbitration_id=0x291 + offset, data=payload, is_extended_id=False))
    wait_until(lambda: seen and seen[-1].fx_n == float(marker), what="the marker sample")
    for w in seen:
        values = np.array([w.fx_n, w.fy_n, w.fz_n, w.mx_nm, w.my_nm, w.mz_nm])
        assert np.all(np.isfinite(values))
        assert np.max(np.abs(values[:3])) <= 20_000.0 and np.max(np.abs(values[3:])) <= 1_000.0
    bus = driver._bus
    assert bus is not None and bus.errors == 0  # nothing raised on the notifier thread


def test_sri_counts_every_out_of_range_reading(
        load_cell: tuple[SriLoadCellDriver, can.BusABC, list[Wrench]]) -> None:
    driver, wire, seen = load_cell
    bad = [(math.nan, 0, 0, 0, 0, 0), (0, math.inf, 0, 0, 0, 0), (0, 0, 3e38, 0, 0, 0),
           (0, 0, 25_000.0, 0, 0, 0), (0, 0, 0, 0, 0, -1500.0)]
    for values in [*bad, (1.0, 2.0, 700.0, 1.0, 2.0, 3.0)]:
        for offset, payload in sri.encode_m8123b2(values):
            wire.send(can.Message(arbitration_id=0x291 + offset, data=payload, is_extended_id=False))
    wait_until(lambda: len(seen) == 1, what="the good sample")
    assert driver.stats.errors == 5 and seen[0].fz_n == 700.0
    assert driver.health(time.monotonic()).errors == 5


# --- CANopen: TPDOs, EMCY, SDO answers nobody asked for, error frames -----------------------

@pytest.fixture
def drive(world: LockedWorld) -> Iterator[tuple[ElmoDrive, can.BusABC, list[JointState]]]:  # noqa: F811
    from framework.config.loader import load_config
    from tests.conftest import CONFIGS

    channel = f"robust-elmo-{next(_channels)}"
    can_cfg = {"interface": "virtual", "channel": channel}
    emulator = Cia402DriveEmulator(world, "knee", 1, can=CanBusConfig(**can_cfg), scale=KNEE)
    emulator.start()
    spec = load_config(CONFIGS / "emulated_rubber_floor.yaml").device
    driver = ElmoDrive.from_config("knee", {
        "can": can_cfg, "node_id": 1, "joint": "knee", "rated_torque_mnm": 330.0, "gear_ratio": 120.0,
        "efficiency": 0.8, "counts_per_rev": 8000, "auto_recover": True, "consumer_timeout_ms": 200,
        "drive_heartbeat_ms": 20, "recover_interval_s": 0.02},
        DeviceContext(device=spec, stale_after_s=1.0))
    seen = _recording(driver)
    driver.start()
    driver.enable()
    wire = can.Bus(interface="virtual", channel=channel)
    yield driver, wire, seen
    wire.shutdown()
    driver.stop()
    emulator.stop()


canopen_frames = st.lists(st.tuples(
    st.sampled_from([0x181, 0x281, 0x081, 0x581, 0x701]),  # TPDO1, TPDO2, EMCY, SDO tx, heartbeat
    st.binary(max_size=8)), min_size=1, max_size=10)


@BOUNDED
@given(frames=canopen_frames, abort=st.integers(0, 0xFFFFFFFF))
def test_canopen_frames(drive: tuple[ElmoDrive, can.BusABC, list[JointState]],
                        frames: list[tuple[int, bytes]], abort: int) -> None:
    driver, wire, seen = drive
    joint = driver._plausible
    assert joint is not None
    for can_id, data in frames:
        wire.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
    # an SDO abort nobody asked for, and an error frame (what a bus going off looks like)
    wire.send(can.Message(arbitration_id=0x581, data=bytes([0x80, 0x00, 0x60, 0x00]) +
                          abort.to_bytes(4, "little"), is_extended_id=False))
    wire.send(can.Message(arbitration_id=0, data=b"", is_error_frame=True))
    n = len(seen)
    for _ in range(4):  # the loop's poll: SYNC, and the drive answers with TPDOs
        driver.poll(time.monotonic())
        driver.command_torque(0.0, time.monotonic())
    wait_until(lambda: len(seen) > n, what="a genuine sample after the bad frames")
    for state in seen:
        assert math.isfinite(state.position_rad) and math.isfinite(state.velocity_rad_s)
        assert joint[0] <= state.position_rad <= joint[1]
        assert abs(state.velocity_rad_s) <= joint[2] and abs(state.torque_nm) <= joint[3]
    driver.health(time.monotonic())  # never raises


def test_implausible_tpdos_are_counted_not_published(
        drive: tuple[ElmoDrive, can.BusABC, list[JointState]]) -> None:
    driver, wire, seen = drive
    wait_until(lambda: seen, what="first sample")
    before_errors, before_seen = driver.implausible, len(seen)
    master = driver.master
    assert master is not None
    bad = [(2**31 - 1, 0, 0), (0, 2**31 - 1, 0), (0, 0, 32_767)]  # position, velocity, torque
    for position, velocity, torque in bad:
        wire.send(can.Message(arbitration_id=0x181, data=cia402.encode_tpdo1(0x0237, position),
                              is_extended_id=False))
        wire.send(can.Message(arbitration_id=0x281, data=cia402.encode_tpdo2(velocity, torque),
                              is_extended_id=False))
    wait_until(lambda: driver.implausible - before_errors >= 3, what="three implausible TPDOs")
    assert driver.implausible - before_errors == 3
    assert all(abs(s.torque_nm) < 1000 for s in seen[before_seen:])


# --- Yost: bytes on the real pseudo-terminal -------------------------------------------------

@pytest.fixture
def imu(world: LockedWorld) -> Iterator[tuple[YostImuDriver, YostEmulator, list[ImuSample]]]:  # noqa: F811
    emulator = YostEmulator(world, FaultPlan().channel("imu"), "pty")
    emulator.start()
    driver = YostImuDriver.from_config("imu", {"port": emulator.port, "rate_hz": 750.0},
                                       DeviceContext(stale_after_s=1.0))
    seen = _recording(driver)
    driver.start()
    yield driver, emulator, seen
    driver.stop()
    emulator.stop()


quats = st.tuples(wild_floats, wild_floats, wild_floats, wild_floats)
vec3 = st.tuples(wild_floats, wild_floats, wild_floats)


@BOUNDED
@given(noise=st.binary(max_size=200),
       packets=st.lists(st.tuples(quats, vec3, vec3), min_size=1, max_size=4))
def test_yost_serial_bytes(imu: tuple[YostImuDriver, YostEmulator, list[ImuSample]], noise: bytes,
                           packets: list[tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]]
                           ) -> None:
    driver, emulator, seen = imu
    slots = list(driver.config.slots)
    for q, gyro, accel in packets:  # checksum-valid packets with hostile values, fresh stamps
        data = yost.encode_stream_data(slots, q, gyro, accel)
        emulator._write(yost.response_packet(driver.config.header_bits, data, yost.STREAM_ECHO,
                                             emulator._timestamp_us()))
    emulator._write(noise)
    n = len(seen)
    wait_until(lambda: len(seen) > n + 5, what="the stream after the bad bytes")
    for sample in seen:
        quat = np.asarray(sample.quat_wxyz)
        assert np.all(np.isfinite(quat)) and abs(float(np.linalg.norm(quat)) - 1.0) <= 0.05
        assert np.max(np.abs(sample.gyro_rad_s)) <= 40.0 and np.max(np.abs(sample.accel_m_s2)) <= 300.0


def test_yost_one_stamp_far_ahead_does_not_stall_the_stream(
        imu: tuple[YostImuDriver, YostEmulator, list[ImuSample]]) -> None:
    driver, emulator, seen = imu
    wait_until(lambda: len(seen) > 10, what="streaming")
    slots = list(driver.config.slots)
    data = yost.encode_stream_data(slots, (1, 0, 0, 0), (0, 0, 0), (0, 0, 9.8))
    ahead = (emulator._timestamp_us() + 600_000_000) & 0xFFFFFFFF  # 10 min ahead, checksum-valid
    emulator._write(yost.response_packet(driver.config.header_bits, data, yost.STREAM_ECHO, ahead))
    n = len(seen)
    # Before: every genuine packet was "older" than the forged stamp for 10 minutes.
    wait_until(lambda: len(seen) > n + 100, what="the genuine stream going on")
    assert driver.stats.dropped <= 2


def test_yost_non_unit_and_nan_quaternions_are_counted(
        imu: tuple[YostImuDriver, YostEmulator, list[ImuSample]]) -> None:
    driver, emulator, seen = imu
    wait_until(lambda: len(seen) > 10, what="streaming")
    errors = driver.stats.errors
    slots = list(driver.config.slots)
    bad = [((math.nan, 0, 0, 0), (0, 0, 0), (0, 0, 9.8)), ((2.0, 0, 0, 0), (0, 0, 0), (0, 0, 9.8)),
           ((1, 0, 0, 0), (1e5, 0, 0), (0, 0, 9.8)), ((1, 0, 0, 0), (0, 0, 0), (0, 0, math.inf)),
           ((1, 0, 0, 0), (0, 0, 0), (0, 0, 5e3))]
    for q, gyro, accel in bad:
        data = yost.encode_stream_data(slots, q, gyro, accel)
        emulator._write(yost.response_packet(driver.config.header_bits, data, yost.STREAM_ECHO,
                                             emulator._timestamp_us()))
    wait_until(lambda: driver.stats.errors - errors >= 5, what="five counted errors")
    assert driver.stats.errors - errors == 5


# --- Insole: datagrams on UDP 127.0.0.1 ------------------------------------------------------

@pytest.fixture
def insole() -> Iterator[tuple[InsoleUdpDriver, Any, list[InsoleFrame]]]:
    import socket

    driver = InsoleUdpDriver.from_config("insole", {"port": 0}, DeviceContext(stale_after_s=1.0))
    seen = _recording(driver)
    driver.start()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    yield driver, sock, seen
    sock.close()
    driver.stop()


insole_bad = st.one_of(
    st.binary(max_size=300),
    st.builds(lambda n, seq, dt, fz, cop: insl.encode(insl.InsolePacket(
        seq, time.time_ns(), time.time_ns() + dt, insl.FLAG_CLOCK_SYNCED, np.zeros(n), fz, 0.0, cop, 0.0)),
        st.integers(0, 300), st.integers(0, 2**32 - 1), st.integers(-10**13, 10**13), wild_floats,
        wild_floats))
_marker_seq = itertools.count(10**6, 3)


@BOUNDED
@given(datagrams=st.lists(insole_bad, min_size=1, max_size=10))
def test_insole_datagrams(insole: tuple[InsoleUdpDriver, Any, list[InsoleFrame]],
                          datagrams: list[bytes]) -> None:
    driver, sock, seen = insole
    for datagram in datagrams:
        sock.sendto(datagram, ("127.0.0.1", driver.port))
    # markers: resync_after in-order frames of a genuine stream, whatever came before
    for _ in range(driver.config.resync_after):
        seq = next(_marker_seq)
        now = time.time_ns()
        sock.sendto(insl.encode(insl.InsolePacket(seq, now, now, insl.FLAG_CLOCK_SYNCED,
                                                  np.full(101, 10.0), 50.0, 0.5, 0.01, 0.0)),
                    ("127.0.0.1", driver.port))
    wait_until(lambda: seen and seen[-1].meta.seq == seq, what="the marker frames")
    for frame in seen:
        assert frame.cells_kpa.shape == (101,) and np.all(np.isfinite(frame.cells_kpa))
        assert np.all(frame.cells_kpa <= 206.9)
        assert all(math.isfinite(v) for v in (frame.fz_n, frame.my_nm, frame.cop_x_m, frame.cop_y_m))
        assert 0.0 <= frame.meta.age_s(frame.meta.t_receive_s) <= 1.0
