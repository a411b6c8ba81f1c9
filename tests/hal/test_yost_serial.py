"""Yost driver against the Yost emulator over a real pseudo-terminal."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import pytest

from framework.signals import Health
from hal.codecs import yost
from hal.drivers.base import DeviceContext
from hal.drivers.yost_imu import YostImuDriver
from hal.emulators.world import LockedWorld
from hal.emulators.yost import YostEmulator
from hal.faults import FaultKind, FaultPlan, FaultPlanConfig, FaultSpec
from tests.hal.conftest import ManualClock, wait_until, walk_windows


@pytest.fixture
def plan() -> FaultPlan:
    return FaultPlan(FaultPlanConfig(seed=1, faults=[]))


def pair(world: LockedWorld, plan: FaultPlan, link: str = "pty") -> tuple[YostEmulator, YostImuDriver]:
    emulator = YostEmulator(world, plan.channel("imu"), link)  # type: ignore[arg-type]
    emulator.start()
    driver = YostImuDriver.from_config("imu", {"port": emulator.port, "rate_hz": 750.0},
                                       DeviceContext(stale_after_s=0.02))
    driver.start()
    return emulator, driver


@pytest.fixture(params=["pty", "tcp"])
def streaming(world: LockedWorld, plan: FaultPlan,
              request: pytest.FixtureRequest) -> Iterator[tuple[YostEmulator, YostImuDriver]]:
    # the pty's slave path, or socket://127.0.0.1:<port> through pyserial's URL handler
    emulator, driver = pair(world, plan, request.param)
    yield emulator, driver
    driver.stop()
    emulator.stop()


def test_configures_and_streams(world: LockedWorld,
                                streaming: tuple[YostEmulator, YostImuDriver]) -> None:
    emulator, driver = streaming
    assert wait_until(lambda: driver.stats.received >= 300)
    # the driver configured the device the documented way
    # identity first, then the settings, each read back, then the stream
    assert emulator.commands[:10] == [0x56, 0xDF, 0xE6, 0xED, 0xDD, 0x50, 0x52, 0xDE, 0x51, 0x53]
    assert emulator.commands[10] == 0x55 and emulator.failures == 0
    assert driver.identity == {"firmware": "08Aug2013A00", "hardware": "USB", "serial": "0012ABCD"}
    assert emulator.header_bits == 0x4F and emulator.interval_us == 1333
    assert emulator.slots == [0x00, 0x26, 0x27]
    assert yost.CMD_START_STREAMING in driver.parser.acks
    sample = driver.latest()
    assert sample is not None
    pitch_world = 0.2 * math.sin(world.now_s())
    assert sample.pitch_rad == pytest.approx(pitch_world, abs=0.01)
    assert sample.accel_m_s2[2] == pytest.approx(9.81, rel=1e-5)
    # fresh at some instant (a loaded machine can make any one instant stale)
    assert wait_until(lambda: driver.health(time.monotonic()).health is Health.OK)
    assert driver.health(time.monotonic()).errors == 0
    assert 0.0 <= sample.meta.age_s(time.monotonic()) < 5.0  # sane stamps, not a latency bound


def test_corruption_loss_duplicates_resync(world: LockedWorld) -> None:
    plan = FaultPlan(FaultPlanConfig(seed=5, faults=[
        FaultSpec(device="imu", kind=FaultKind.CORRUPT, probability=0.05),
        FaultSpec(device="imu", kind=FaultKind.LOSS, probability=0.05),
        FaultSpec(device="imu", kind=FaultKind.DUPLICATE, probability=0.05),
        FaultSpec(device="imu", kind=FaultKind.DELAY, probability=0.02, delay_s=0.004),
    ]))
    emulator, driver = pair(world, plan)
    try:
        assert wait_until(lambda: driver.stats.received >= 500, timeout_s=5.0)
    finally:
        driver.stop()
        emulator.stop()
    injected = plan.injected()["imu"]
    assert injected["corrupt"] > 5
    # every corrupted packet costs one resync (a bit flip can also hit a dropped copy)
    assert 1 <= driver.parser.resyncs <= injected["corrupt"] + 1
    assert driver.stats.dropped >= injected["duplicate"] // 2  # repeated timestamps


def test_header_failure_stream_kill_and_recovery(world: LockedWorld) -> None:
    clock = ManualClock()
    plan = FaultPlan(FaultPlanConfig(faults=[
        FaultSpec(device="imu", kind=FaultKind.DEVICE_FAULT, start_s=0.15, duration_s=0.1),
        FaultSpec(device="imu", kind=FaultKind.DISCONNECT, start_s=0.35, duration_s=0.2),
        FaultSpec(device="imu", kind=FaultKind.STALE, start_s=0.65, duration_s=0.1),
    ]), clock=clock)
    emulator, driver = pair(world, plan)

    def state() -> Health:
        return driver.health(time.monotonic()).health

    try:
        seen = walk_windows(clock, [
            (0.05, "ok", lambda: state() is Health.OK),
            (0.20, "fault", lambda: state() is Health.FAULT),
            (0.30, "fault over", lambda: state() is Health.OK),
            (0.40, "killed", lambda: state() is Health.STALE),
            (0.60, "back", lambda: state() is Health.OK),
            (0.70, "stale", lambda: state() is Health.STALE),
            (0.90, "recovered", lambda: state() is Health.OK)])
    finally:
        driver.stop()
        emulator.stop()
    assert all(seen.values()), seen


def test_a_sensor_that_does_not_answer_as_expected_is_refused(world: LockedWorld) -> None:
    from hal.errors import DeviceOpenError

    cases = [({"firmware": "garbage-fw!!"}, {}, r"firmware version 'garbage-fw!!' is not a 3-Space"),
             ({"serial_number": 0x1234}, {"expected_serial": 0x9999},
              r"serial number 00001234, expected 00009999")]
    for emulator_kwargs, params, message in cases:
        emulator = YostEmulator(world, link="pty", **emulator_kwargs)  # type: ignore[arg-type]
        emulator.start()
        driver = YostImuDriver.from_config("imu", {"port": emulator.port, **params}, DeviceContext())
        try:
            with pytest.raises(DeviceOpenError, match=message):
                driver.start()
            assert yost.CMD_START_STREAMING not in emulator.commands and not emulator.streaming
        finally:
            driver.stop()
            emulator.stop()
