"""Elmo driver against the CiA 402 drive emulator over python-can's virtual bus."""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from framework.config.device import DeviceSpec
from framework.config.loader import load_data_file
from framework.signals import Health
from hal.codecs import cia402
from hal.codecs.cia402 import DriveState, TorqueScale
from hal.drivers.base import DeviceContext
from hal.drivers.elmo import DriveError, ElmoDrive
from hal.emulators.cia402_drive import Cia402DriveEmulator
from hal.emulators.world import LockedWorld
from hal.faults import FaultKind, FaultPlan, FaultPlanConfig, FaultSpec
from hal.transports.can_bus import CanBusConfig
from tests.hal.conftest import ManualClock, wait_until, walk_windows

_channels = itertools.count()
KNEE = TorqueScale(330.0, 120.0, 0.8, 8000)


def rig(world: LockedWorld, plan: FaultPlan, auto_recover: bool = True,
        joints: tuple[str, ...] = ("knee",), **overrides: object) -> tuple[list[Cia402DriveEmulator],
                                                                           list[ElmoDrive]]:
    channel = f"elmo-test-{next(_channels)}"
    emulators, drives = [], []
    for node_id, joint in enumerate(joints, start=1):
        can = {"interface": "virtual", "channel": channel}
        emulator = Cia402DriveEmulator(world, joint, node_id, can=CanBusConfig(**can),
                                       scale=KNEE, faults=plan.channel(joint))
        emulator.start()
        params = {"can": can, "node_id": node_id, "joint": joint, "rated_torque_mnm": 330.0,
                  "gear_ratio": 120.0, "efficiency": 0.8, "counts_per_rev": 8000,
                  "auto_recover": auto_recover, "consumer_timeout_ms": 60,
                  "drive_heartbeat_ms": 20, "recover_interval_s": 0.02, **overrides}
        drive = ElmoDrive.from_config(joint, params, DeviceContext(stale_after_s=0.02))
        drive.start()
        drive.enable()
        emulators.append(emulator)
        drives.append(drive)
    return emulators, drives


def tick(drives: list[ElmoDrive], torque_nm: float, n: int, period_s: float = 1 / 166) -> None:
    for _ in range(n):
        now = time.monotonic()
        for d in drives:
            d.poll(now)
        for d in drives:
            d.command_torque(torque_nm, now)
        time.sleep(period_s)


@pytest.fixture
def knee(world: LockedWorld) -> Iterator[tuple[Cia402DriveEmulator, ElmoDrive]]:
    emulators, drives = rig(world, FaultPlan())
    yield emulators[0], drives[0]
    drives[0].stop()
    emulators[0].stop()


def test_configuration_enable_and_torque_path(world: LockedWorld,
                                             knee: tuple[Cia402DriveEmulator, ElmoDrive]) -> None:
    emulator, drive = knee
    assert emulator.mapping_ok  # the driver's SDO writes built the documented PDO maps
    assert emulator.local is not None and emulator.local.nmt.state == "OPERATIONAL"
    consumer = emulator._od_u32(0x1016, 1)
    assert (consumer >> 16, consumer & 0xFFFF) == (100, 60)
    assert emulator._od_i16(0x6007, 0) == 3
    assert drive.drive_state is DriveState.OPERATION_ENABLED
    tick([drive], 10.0, 20)
    # 10 N m -> per-mille through rated torque, gear and efficiency -> the world
    assert emulator.applied_torque_nm == pytest.approx(KNEE.permille_to_nm(KNEE.nm_to_permille(10.0)))
    assert world.inner.torque["knee"] == pytest.approx(10.0, abs=0.02)
    state = drive.latest()
    assert state is not None
    _t, q, _qd, tau = world.joint_reading("knee")
    assert state.position_rad == pytest.approx(q, abs=0.02)
    assert state.torque_nm == pytest.approx(tau, abs=0.05)
    health = drive.health(time.monotonic())
    assert health.health is Health.OK, health.reason
    assert health.lost == 0 and health.received >= 19
    drive.disable()
    assert wait_until(lambda: world.inner.torque["knee"] == 0.0)


def test_two_drives_share_one_sync(world: LockedWorld) -> None:
    emulators, drives = rig(world, FaultPlan(), joints=("knee", "ankle"))
    try:
        syncs0 = [e.syncs for e in emulators]
        tick(drives, 1.0, 30)
        master = drives[0].master
        assert master is drives[1].master
        counts = [e.syncs - s for e, s in zip(emulators, syncs0, strict=True)]
        # one SYNC per tick for both drives (a poll adds one only if a tick had no write)
        assert counts[0] == counts[1] and 30 <= counts[0] <= 31, counts
        assert all(d.health(time.monotonic()).health is not Health.FAULT for d in drives)
        assert all(d.stats.received >= 29 for d in drives)
    finally:
        for d in drives:
            d.stop()
        for e in emulators:
            e.stop()


def test_lost_controller_heartbeat_quick_stops_and_recovers(
        world: LockedWorld, knee: tuple[Cia402DriveEmulator, ElmoDrive]) -> None:
    emulator, drive = knee
    tick([drive], 5.0, 10)
    assert drive.master is not None
    drive.master.heartbeat_enabled = False  # the loop "hangs": no heartbeat, no SYNC
    assert wait_until(lambda: emulator.state is DriveState.QUICK_STOP_ACTIVE, timeout_s=1.0)
    assert world.inner.torque["knee"] == 0.0
    assert cia402.EMCY_HEARTBEAT_LOST in emulator.emcy_sent
    assert wait_until(lambda: drive.emcy is not None and drive.emcy.code == 0x8130)
    drive.master.heartbeat_enabled = True
    tick([drive], 5.0, 20)
    assert drive.drive_state is DriveState.OPERATION_ENABLED
    assert world.inner.torque["knee"] == pytest.approx(5.0, abs=0.02)


def test_drive_fault_bus_off_stale_loss_detected_and_recovered(world: LockedWorld) -> None:
    clock = ManualClock()
    plan = FaultPlan(FaultPlanConfig(seed=2, faults=[
        FaultSpec(device="knee", kind=FaultKind.LOSS, probability=0.05),
        FaultSpec(device="knee", kind=FaultKind.CORRUPT, probability=0.03),
        FaultSpec(device="knee", kind=FaultKind.DUPLICATE, probability=0.03),
        FaultSpec(device="knee", kind=FaultKind.DEVICE_FAULT, start_s=0.3, duration_s=0.1),
        FaultSpec(device="knee", kind=FaultKind.DISCONNECT, start_s=0.7, duration_s=0.15),
        FaultSpec(device="knee", kind=FaultKind.STALE, start_s=1.2, duration_s=0.1),
    ]), clock=clock)
    emulators, drives = rig(world, plan)
    emulator, drive = emulators[0], drives[0]
    reasons: dict[Health, list[str]] = {}

    def state(want: Health, reason: str = "") -> bool:
        health = drive.health(time.monotonic())
        if health.health is want:
            reasons.setdefault(want, []).append(health.reason)
            return reason in health.reason
        return False

    try:
        seen = walk_windows(clock, [
            (0.1, "frame faults", lambda: (h := drive.health(time.monotonic())).lost >= 1 and h.errors >= 1),
            # (on a loaded machine a late heartbeat can be the first fault reason seen)
            (0.35, "device_fault", lambda: state(Health.FAULT, "EMCY 0x2310")),
            (0.5, "reset", lambda: state(Health.OK)),
            (0.75, "bus_off", lambda: "heartbeat lost" in drive.health(time.monotonic()).reason),
            (1.0, "back", lambda: state(Health.OK)),
            (1.25, "stale", lambda: state(Health.STALE)),
            (1.5, "recovered", lambda: state(Health.OK) and drive.drive_state is DriveState.OPERATION_ENABLED),
        ], between=lambda: tick([drive], 3.0, 1))
    finally:
        drive.stop()
        emulator.stop()
    assert all(seen.values()), (seen, drive.health(time.monotonic()), drive.drive_state)
    assert any("drive in fault" in r for r in reasons[Health.FAULT])
    assert drive.recoveries >= 1
    assert world.inner.torque["knee"] == pytest.approx(3.0, abs=0.02)


def test_without_auto_recover_the_drive_stays_off_until_reset(world: LockedWorld) -> None:
    clock = ManualClock()
    plan = FaultPlan(FaultPlanConfig(faults=[
        FaultSpec(device="knee", kind=FaultKind.DEVICE_FAULT, start_s=0.3, duration_s=0.05)]),
        clock=clock)
    emulators, drives = rig(world, plan, auto_recover=False)
    emulator, drive = emulators[0], drives[0]
    try:
        tick([drive], 2.0, 10)
        assert world.inner.torque["knee"] == pytest.approx(2.0, abs=0.02)
        clock.t_s = 0.32
        assert wait_until(lambda: (tick([drive], 2.0, 1), drive.drive_state is DriveState.FAULT)[1], 10.0)
        clock.t_s = 0.45  # the cause is gone, but nobody reset the drive
        tick([drive], 2.0, 20)
        assert drive.drive_state is DriveState.FAULT
        assert world.inner.torque["knee"] == 0.0
        drive.reset_fault()
        assert wait_until(lambda: (tick([drive], 2.0, 1),
                                   drive.drive_state is DriveState.OPERATION_ENABLED)[1], 10.0)
        tick([drive], 2.0, 3)
        assert world.inner.torque["knee"] == pytest.approx(2.0, abs=0.02)
    finally:
        drive.stop()
        emulator.stop()


def test_missing_drive_fails_to_start_with_a_named_error() -> None:
    params = {"can": {"interface": "virtual", "channel": "nobody-home"}, "node_id": 9, "joint": "knee"}
    device = load_data_file("devices", "ampro3", DeviceSpec, Path(__file__).parent)
    drive = ElmoDrive.from_config("knee", params, DeviceContext(device=device))
    with pytest.raises(DriveError, match=r"drive 'knee' \(node 9 on nobody-home\)"):
        drive.start()


def test_a_drive_that_does_not_answer_as_expected_is_refused(world: LockedWorld) -> None:
    cases = [({"supported_modes": 0x0001}, {}, r"mode 10 is not among its supported modes 0x0001"),
             ({}, {"expected_product_code": 0xDEAD}, r"product code 0x00010000, expected 0x0000DEAD"),
             ({}, {"expected_vendor_id": 0x1234}, r"vendor id 0x0000009A, expected 0x00001234")]
    for emulator_kwargs, params, message in cases:
        can = {"interface": "virtual", "channel": f"elmo-refuse-{next(_channels)}"}
        emulator = Cia402DriveEmulator(world, "knee", 3, CanBusConfig(**can), KNEE, **emulator_kwargs)
        emulator.start()
        drive = ElmoDrive.from_config("knee", {
            "can": can, "node_id": 3, "joint": "knee", "rated_torque_mnm": 330.0, "gear_ratio": 120.0,
            "efficiency": 0.8, "counts_per_rev": 8000, **params}, DeviceContext())
        try:
            with pytest.raises(DriveError, match=r"drive 'knee' \(node 3 on elmo-refuse-\d+\): " + message):
                drive.start()
            assert emulator.nmt_state != 5 and emulator.state is DriveState.SWITCH_ON_DISABLED
        finally:
            drive.stop()
            emulator.stop()


def test_enable_from_a_running_loop_is_carried_out_by_the_ticks(
        world: LockedWorld, knee: tuple[Cia402DriveEmulator, ElmoDrive]) -> None:
    emulator, drive = knee
    tick([drive], 2.0, 5)
    drive.disable()  # as the layer does when the safety layer reports the drives lost
    tick([drive], 2.0, 5)
    assert emulator.state is not DriveState.OPERATION_ENABLED and world.inner.torque["knee"] == 0.0
    drive.enable()  # returns at once: the loop's ticks run the sequence
    assert drive._want_enabled
    assert wait_until(lambda: (tick([drive], 2.0, 1), emulator.state is DriveState.OPERATION_ENABLED)[1])
    tick([drive], 2.0, 3)
    assert world.inner.torque["knee"] == pytest.approx(2.0, abs=0.02)


def test_drives_lost_then_back_are_re_enabled_not_disabled_again_every_other_tick(
        world: LockedWorld) -> None:
    """The layer disables the drives when the safety layer reports them lost and enables
    them when they are back. While the enable sequence runs (one controlword per SYNC) the
    drive must not report a fault: a rule like the safety layer's (any joint faulted ->
    disable) would otherwise disable it again on the next tick, for good (seen under load
    in the emulated trial)."""
    from framework.signals import JointCommand
    from hal.interfaces import HardwareLayer

    # timeouts far above a loaded machine's stalls (60 ms seen): a heartbeat lost or a consumer
    # quick stop under load is a real fault, and would add a transition this test does not count
    emulators, drives = rig(world, FaultPlan(), joints=("knee", "ankle"), drive_heartbeat_ms=500,
                            consumer_timeout_ms=3000)
    layer = HardwareLayer(joints={d.config.joint: d for d in drives})
    for d in drives:
        d.enter_loop()  # as HardwareLayer.start does: from here the ticks receive
    transitions = 0
    enabled = True

    def tick(force_off: bool = False) -> None:
        nonlocal enabled, transitions
        now = time.monotonic()
        frame = layer.read(now)
        faulted = any(h.health is Health.FAULT for h in frame.devices)
        want = not (force_off or faulted)
        transitions += want != enabled
        enabled = want
        layer.write(JointCommand(now, {"knee": 1.0, "ankle": 1.0}, enabled))
        time.sleep(1 / 166)

    try:
        assert wait_until(lambda: (tick(), all(d.drive_state is DriveState.OPERATION_ENABLED
                                               for d in drives))[1])
        for _ in range(5):
            tick()
        for _ in range(3):
            tick(force_off=True)  # "drives lost" for three ticks
        assert wait_until(lambda: (tick(), all(e.state is not DriveState.OPERATION_ENABLED
                                               for e in emulators))[1])
        # back: enabled again, and it stays so (no disable on every other tick)
        assert wait_until(lambda: (tick(), enabled and all(
            d.drive_state is DriveState.OPERATION_ENABLED for d in drives))[1], 5.0)
        for _ in range(20):
            tick()
        assert enabled and transitions == 2, transitions  # off once, on once
        assert world.inner.torque["knee"] == pytest.approx(1.0, abs=0.02)
        assert all(d.health(time.monotonic()).health is not Health.FAULT for d in drives)
    finally:
        for d in drives:
            d.stop()
        for e in emulators:
            e.stop()


def test_an_enable_that_does_not_complete_is_a_fault_after_the_timeout(
        knee: tuple[Cia402DriveEmulator, ElmoDrive]) -> None:
    _emulator, drive = knee
    drive.enter_loop()
    tick([drive], 0.0, 3)
    drive.disable()
    tick([drive], 0.0, 5)
    drive.enable()
    assert drive.health(time.monotonic()).health is not Health.FAULT  # enabling: no fault yet
    drive._enable_requested_s -= drive.config.enable_timeout_s + 0.1  # the request is old
    drive.drive_state = DriveState.SWITCHED_ON  # and the drive is still not enabled
    health = drive.health(time.monotonic())
    assert health.health is Health.FAULT and "drive not enabled (switched on)" in health.reason
