"""SRI load-cell driver against its emulator over python-can's virtual bus."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest

from framework.signals import Health
from hal.drivers.base import DeviceContext
from hal.drivers.sri_loadcell import SriLoadCellDriver
from hal.emulators.sri_loadcell import SriLoadCellEmulator
from hal.emulators.world import LockedWorld
from hal.faults import FaultKind, FaultPlan, FaultPlanConfig, FaultSpec
from hal.transports.can_bus import CanBusConfig
from tests.hal.conftest import ManualClock, wait_until, walk_windows

_channels = itertools.count()


def rig(world: LockedWorld, layout: str, mode: str, plan: FaultPlan,
        calibration: list[list[float]] | None = None) -> tuple[SriLoadCellEmulator, SriLoadCellDriver]:
    can = {"interface": "virtual", "channel": f"sri-test-{next(_channels)}"}
    data_id = 0x1F0 if layout == "m8128" else 0x291
    emulator = SriLoadCellEmulator(world, CanBusConfig(**can), layout, request_id=0x0F0,  # type: ignore[arg-type]
                                   data_id=data_id, faults=plan.channel("load_cell"))
    emulator.start()
    params: dict[str, object] = {"can": can, "layout": layout, "mode": mode, "request_id": 0x0F0,
                                 "data_id": data_id}
    if calibration is not None:
        params["calibration"] = calibration
    driver = SriLoadCellDriver.from_config("load_cell", params, DeviceContext(stale_after_s=0.02))
    driver.start()
    return emulator, driver


def poll_ticks(driver: SriLoadCellDriver, n: int) -> None:
    for _ in range(n):
        driver.poll(time.monotonic())
        time.sleep(0.004)


@pytest.mark.parametrize("layout", ["m8128", "m8123b2"])
def test_poll_once_per_tick_matches_world_and_calibration(world: LockedWorld, layout: str) -> None:
    scale = np.diag([1.0, 2.0, 1.0, 1.0, 1.0, 0.5])
    emulator, driver = rig(world, layout, "poll", FaultPlan(), scale.tolist())
    try:
        poll_ticks(driver, 40)
        assert wait_until(lambda: driver.stats.received >= 39)
        wrench = driver.latest()
        assert wrench is not None
        _t, reading = world.load_cell_reading()
        assert wrench.fy_n == pytest.approx(2.0 * reading[1], rel=1e-5)  # calibrated
        assert wrench.fz_n == pytest.approx(reading[2], abs=5.0)  # the world moves between
        assert wrench.mz_nm == pytest.approx(0.5 * reading[5], rel=1e-5)
        assert emulator.samples_sent == driver.requests
        health = driver.health(time.monotonic())
        assert health.health is Health.OK and health.lost == 0 and health.errors == 0
        driver.zero()
        seq = wrench.meta.seq
        poll_ticks(driver, 2)  # the answers arrive asynchronously: wait for one, not for time
        assert wait_until(lambda: (w := driver.latest()) is not None and w.meta.seq > seq)
        wrench = driver.latest()
        assert wrench is not None and abs(wrench.fy_n) < 1e-6  # fy is constant in the world
    finally:
        driver.stop()
        emulator.stop()


def test_streaming_mode_and_fault_classes(world: LockedWorld) -> None:
    clock = ManualClock()
    plan = FaultPlan(FaultPlanConfig(seed=4, faults=[
        FaultSpec(device="load_cell", kind=FaultKind.CORRUPT, probability=0.02),
        FaultSpec(device="load_cell", kind=FaultKind.LOSS, probability=0.02),
        FaultSpec(device="load_cell", kind=FaultKind.DEVICE_FAULT, start_s=0.3, duration_s=0.1),
        FaultSpec(device="load_cell", kind=FaultKind.STALE, start_s=0.6, duration_s=0.1),
    ]), clock=clock)
    emulator, driver = rig(world, "m8128", "stream", plan)

    def state() -> Health:
        return driver.health(time.monotonic()).health

    try:
        # enough stream before the windows for the 2 % frame faults to have struck
        seen = walk_windows(clock, [
            (0.1, "streaming", lambda: emulator.samples_sent > 300),
            (0.35, "device_fault", lambda: state() is Health.FAULT),
            (0.5, "back", lambda: state() is Health.OK),
            (0.65, "stale", lambda: state() is Health.STALE),
            (0.8, "recovered", lambda: state() is Health.OK)])
    finally:
        driver.stop()
        emulator.stop()
    assert all(seen.values()), seen
    # Not received by design: the 2 % loss, the 2 % corruption, and what was sent in the
    # device-fault (NaN values) and stale (repeated packet numbers) windows. Half of what
    # was sent must arrive.
    assert driver.stats.received >= 0.5 * emulator.samples_sent
    assert driver.health(time.monotonic()).errors >= 1  # checksums caught the flipped bits
    assert driver.stats.lost >= 1  # packet-number gaps


def test_calibration_must_be_six_by_six() -> None:
    from hal.drivers.base import DriverConfigError

    with pytest.raises(DriverConfigError, match="6x6"):
        SriLoadCellDriver.from_config("lc", {"calibration": [[1.0]]}, DeviceContext())
