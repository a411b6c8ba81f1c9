"""HAL assembly: hardware mode through the registry, emulated mode end to end
(child process with the simulated world; SLCAN, pty and UDP transports)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from framework.config.loader import load_config
from framework.scheduler import apply_realtime_settings, restore_realtime_state, save_realtime_state
from framework.signals import Health, JointCommand
from hal.build import (
    ClockedHardwareLayer,
    HalBuildConfigError,
    build_emulated_hal,
    build_hardware_hal,
)
from hal.drivers.insole_udp import InsoleUdpDriver

ROOT = Path(__file__).resolve().parents[2]


def test_hardware_mode_builds_from_the_registry() -> None:
    config = load_config(ROOT / "configs/emulated_rubber_floor.yaml", [
        "hal.mode=hardware", "hal.devices={insole: {type: insole_udp, params: {port: 0}}}"])
    hal = build_hardware_hal(config)
    assert isinstance(hal, ClockedHardwareLayer)
    assert isinstance(hal.insole, InsoleUdpDriver) and hal.joints == {}
    assert hal.insole.stale_after_s == pytest.approx(config.hal.stale_after_s["insole"])
    empty = load_config(ROOT / "configs/emulated_rubber_floor.yaml", ["hal.mode=hardware"])
    with pytest.raises(HalBuildConfigError, match=r"needs hal\.devices"):
        build_hardware_hal(empty)


@pytest.mark.slow
def test_emulated_hal_streams_every_device_through_the_child_process() -> None:
    config = load_config(ROOT / "configs/emulated_rubber_floor.yaml", [])
    hal, emulators = build_emulated_hal(config)
    # as ControlLoop.run does: the emulator process runs at the config's SCHED_FIFO priority, so
    # a time-shared "loop" here could be starved into missing the drives' heartbeat deadline
    saved = save_realtime_state()
    apply_realtime_settings(config.scheduler.rt)
    emulators.start()
    hal.start()
    try:
        period = 1.0 / config.scheduler.rate_hz
        t0 = time.perf_counter() + period
        frame = None
        for k in range(250):
            while time.perf_counter() < t0 + k * period:
                time.sleep(0.0003)
            frame = hal.read(k * period)
            hal.write(JointCommand(k * period, {"knee": 0.0, "ankle": 0.0}))
        assert frame is not None
        health = {d.name: d for d in frame.devices}
        assert set(health) == {"knee", "ankle", "load_cell", "imu", "insole"}
        for name, h in health.items():
            assert h.received > 50, (name, h)
            assert h.health is not Health.FAULT, (name, h.reason)
        assert set(frame.joints) == {"knee", "ankle"}
        assert frame.insole is not None and frame.insole.cells_kpa.shape == (101,)
        assert emulators.truth() is not None
    finally:
        hal.stop()
        emulators.stop()
        restore_realtime_state(saved)
