"""Insole receiver against the real sender over UDP on 127.0.0.1."""

from __future__ import annotations

import time

import numpy as np
import pytest

from framework.config.device import InsoleGeometry
from framework.insole import insole_layout
from framework.signals import Health
from hal.codecs import insole_udp as insl
from hal.drivers.base import DeviceContext
from hal.drivers.insole_udp import InsoleUdpDriver
from hal.emulators.insole import WorldInsoleSource
from hal.emulators.world import LockedWorld
from hal.faults import FaultKind, FaultPlan, FaultPlanConfig, FaultSpec
from hal.insole_sender import (
    InsoleSender,
    InsoleSenderError,
    ReplaySource,
    SyntheticGaitSource,
    insole_sender_main,
    summarize,
)
from tests.hal.conftest import ManualClock, wait_until, walk_windows

LAYOUT = insole_layout(InsoleGeometry())


def make_driver(stale_after_s: float = 0.015) -> InsoleUdpDriver:
    driver = InsoleUdpDriver.from_config("insole", {"port": 0}, DeviceContext(stale_after_s=stale_after_s))
    driver.start()
    return driver


def test_streaming_frames_match_the_world(world: LockedWorld) -> None:
    driver = make_driver()
    sender = InsoleSender(("127.0.0.1", driver.port), WorldInsoleSource(world), LAYOUT, rate_hz=200.0)
    sender.start()
    try:
        assert wait_until(lambda: driver.stats.received >= 40)
        frame = driver.latest()
        assert frame is not None
        assert frame.cells_kpa.shape == (101,)
        fz, my, _, _ = summarize(frame.cells_kpa, LAYOUT)
        assert frame.fz_n == pytest.approx(fz, rel=1e-3)  # 0.1 kPa quantisation
        assert frame.my_nm == pytest.approx(my, rel=1e-2, abs=1e-3)
        now = time.monotonic()
        health = driver.health(now)
        assert health.health is Health.OK
        assert health.lost == 0 and health.errors == 0
        assert 0.0 <= frame.meta.age_s(now) < 0.05
        assert 0.0 <= driver.one_way_delay_s < 0.01
    finally:
        sender.stop()
        driver.stop()
    time.sleep(0.03)
    assert driver.health(time.monotonic()).health is Health.STALE


def test_every_fault_class_is_detected_and_counted(world: LockedWorld) -> None:
    plan = FaultPlan(FaultPlanConfig(seed=3, faults=[
        FaultSpec(device="insole", kind=FaultKind.LOSS, probability=0.1),
        FaultSpec(device="insole", kind=FaultKind.CORRUPT, probability=0.05),
        FaultSpec(device="insole", kind=FaultKind.DUPLICATE, probability=0.05),
        FaultSpec(device="insole", kind=FaultKind.REORDER, probability=0.05),
    ]))
    driver = make_driver()
    sender = InsoleSender(("127.0.0.1", driver.port), WorldInsoleSource(world), LAYOUT,
                          rate_hz=200.0, faults=plan.channel("insole"))
    sender.start()
    try:
        assert wait_until(lambda: driver.stats.received >= 150, timeout_s=5.0)
    finally:
        sender.stop()
    injected = plan.injected()["insole"]
    stats = driver.stats
    assert injected["loss"] > 0 and injected["corrupt"] > 0
    assert stats.errors >= 1  # corrupted datagrams rejected by the CRC
    assert stats.dropped >= 1  # duplicates and the late half of each reordered pair
    assert stats.lost >= injected["loss"] * 0.5
    driver.stop()


def test_fault_flag_disconnect_and_recovery(world: LockedWorld) -> None:
    clock = ManualClock()
    plan = FaultPlan(FaultPlanConfig(faults=[
        FaultSpec(device="insole", kind=FaultKind.DEVICE_FAULT, start_s=0.10, duration_s=0.10),
        FaultSpec(device="insole", kind=FaultKind.DISCONNECT, start_s=0.30, duration_s=0.10),
        FaultSpec(device="insole", kind=FaultKind.STALE, start_s=0.50, duration_s=0.10),
    ]), clock=clock)
    driver = make_driver()
    sender = InsoleSender(("127.0.0.1", driver.port), WorldInsoleSource(world), LAYOUT,
                          rate_hz=200.0, faults=plan.channel("insole"))
    sender.start()

    def state() -> Health:
        return driver.health(time.monotonic()).health

    try:
        seen = walk_windows(clock, [
            (0.05, "ok", lambda: state() is Health.OK),
            (0.15, "fault", lambda: state() is Health.FAULT),
            (0.25, "fault over", lambda: state() is Health.OK),
            (0.35, "disconnect", lambda: state() is Health.STALE),
            (0.45, "back", lambda: state() is Health.OK),
            (0.55, "stale", lambda: state() is Health.STALE),
            (0.80, "recovered", lambda: state() is Health.OK)])
    finally:
        sender.stop()
        driver.stop()
    assert all(seen.values()), seen
    kinds = [k for k, _ in plan.drain_events()]
    assert kinds.count("fault_start") == 3 and kinds.count("fault_end") == 3


def test_late_duplicate_and_gap_rules() -> None:
    driver = InsoleUdpDriver.from_config("insole", {"port": 0}, DeviceContext())
    now_ns = time.time_ns()

    def dgram(seq: int) -> bytes:
        return insl.encode(insl.InsolePacket(seq, now_ns, now_ns, insl.FLAG_CLOCK_SYNCED,
                                             np.zeros(101), 0.0, 0.0, 0.0, 0.0))

    for seq in (1, 2, 5, 5, 4, 6):
        driver.handle_datagram(dgram(seq), now_ns, 1.0)
    assert (driver.stats.received, driver.stats.lost, driver.stats.dropped) == (4, 2, 2)
    frame = driver.latest()
    assert frame is not None and frame.meta.seq == 6


def test_sender_main_and_replay(tmp_path) -> None:  # type: ignore[no-untyped-def]
    source = SyntheticGaitSource(LAYOUT)
    cells = np.stack([source.cells_at(p) for p in np.linspace(0, 0.99, 50)])
    path = tmp_path / "trial.npz"
    np.savez(path, t_s=np.arange(50) / 200.0, cells_kpa=cells)
    driver = make_driver()
    try:
        sent = insole_sender_main("127.0.0.1", driver.port, "replay", 200.0, duration_s=0.2,
                                  replay_path=str(path))
        assert sent >= 20
        assert wait_until(lambda: driver.stats.received >= sent - 2)
        assert driver.stats.lost == 0
    finally:
        driver.stop()
    with pytest.raises(InsoleSenderError, match="unknown insole source"):
        insole_sender_main("127.0.0.1", 9, "camera")
    with pytest.raises(InsoleSenderError, match="t_s and cells_kpa"):
        np.savez(tmp_path / "bad.npz", x=np.zeros(3))
        ReplaySource(tmp_path / "bad.npz")
