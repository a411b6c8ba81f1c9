"""No input can kill the tick: a failing stage is an event and a faulted input, the
loop goes on, and a long run of failures ends in a controlled stop."""

from __future__ import annotations

import math

import pytest

from framework.config import load_config
from framework.loop import ControlLoop
from framework.registry import HAL_MODES, Registry
from framework.safety import SafetyFlag
from framework.services import ServiceSet
from framework.signals import DeviceHealth, Health, JointState, SampleMeta, SensorFrame
from hal.interfaces import HardwareLayer, JointActuator
from tests.conftest import CONFIGS


class FlakyJoint(JointActuator):
    """A joint whose driver raises on the reads listed in ``raise_on``."""

    def __init__(self, name: str, raise_on: set[int]) -> None:
        super().__init__(name)
        self.reads = 0
        self.raise_on = raise_on
        self.enabled = False
        self.torques: list[float] = []

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def enable(self) -> None:
        self.enabled = True

    def disable(self) -> None:
        self.enabled = False

    def latest(self) -> JointState:
        self.reads += 1
        if self.reads in self.raise_on:
            raise ValueError("3 cells in a 101-cell layout")  # what a malformed frame did
        t = self.reads * 0.001
        return JointState(self.name, 0.2, 0.0, 0.0, SampleMeta(t, t, self.reads))

    def command_torque(self, torque_nm: float, now_s: float) -> None:
        self.torques.append(torque_nm)

    def health(self, now_s: float) -> DeviceHealth:
        return DeviceHealth(self.name, Health.OK, 1000.0, 0.0, self.reads, 0, 0)


def flaky_loop(raise_on: set[int], name: str, extra: list[str] | None = None) -> tuple[ControlLoop, FlakyJoint]:
    knee = FlakyJoint("knee", raise_on)

    def open_flaky(config: object, services: ServiceSet) -> HardwareLayer:
        return HardwareLayer(joints={"knee": knee, "ankle": FlakyJoint("ankle", set())})

    registry = Registry()
    registry.inject(HAL_MODES, "flaky", open_flaky)
    config = load_config(CONFIGS / "bench_stand.yaml", ["scheduler.realtime=false", "hal.mode=flaky",
                                                        f"telemetry.name={name}", *(extra or [])],
                         check_plugins=False)
    return ControlLoop.from_config(config, registry, telemetry=False), knee


def test_a_read_that_raises_faults_the_joints_for_that_tick_and_the_loop_goes_on(telemetry_name: str) -> None:
    loop, knee = flaky_loop({5, 6}, telemetry_name)
    summary = loop.run(max_ticks=40)
    assert summary["ticks"] == 40 and summary["stop_reason"] == "completed"
    assert knee.torques[4] == 0.0 and knee.torques[5] == 0.0  # the failed reads' ticks: zero torque
    kinds = [(e["kind"], e["detail"].split(":")[0]) for e in summary["safety_events"]]
    assert kinds.count(("stage_failed", "read")) == 1  # once per failing run, not per tick
    assert ("stage_recovered", "read") in kinds and ("drives_lost", "joint feedback lost") in kinds
    assert knee.enabled is False  # stopped at the end of the run


def test_drives_are_disabled_while_reads_fail_and_the_record_says_so(telemetry_name: str) -> None:
    loop, knee = flaky_loop({3}, telemetry_name)
    loop.hal.start()
    for i in range(3):
        loop.tick(i, i * loop.dt, 0.0)
    assert not knee.enabled and loop.rec["safety_flags"] & SafetyFlag.DRIVES_LOST
    assert math.isnan(float(loop.rec["joint_pos_rad"][0]))
    loop.tick(3, 3 * loop.dt, 0.0)
    assert knee.enabled  # feedback is back: drives re-enabled, torque ramps from zero
    loop.hal.stop()


def test_a_run_of_failures_ends_in_a_controlled_stop(telemetry_name: str) -> None:
    loop, knee = flaky_loop(set(range(10, 10_000)), telemetry_name,
                            ["scheduler.max_consecutive_stage_failures=7"])
    summary = loop.run(max_ticks=1000)
    assert summary["ticks"] == 9 + 7
    assert summary["stop_reason"] == "stage failures: read failed 7 ticks in a row"
    assert any(e["kind"] == "controlled_stop" for e in summary["safety_events"])
    assert not knee.enabled and all(tau == 0.0 for tau in knee.torques[9:])


class BrokenEstimator:
    def update(self, frame: SensorFrame) -> None:
        raise RecursionError("a corrupt insole map")


def test_an_estimator_that_raises_is_an_event_and_the_loop_goes_on(telemetry_name: str) -> None:
    loop, knee = flaky_loop(set(), telemetry_name)
    loop.estimator = BrokenEstimator()  # type: ignore[assignment]
    loop.hal.start()
    for i in range(5):
        assert loop.tick(i, i * loop.dt, 0.0)
    loop.hal.stop()
    events = [e for e in loop.events if e["kind"] == "stage_failed"]
    assert len(events) == 1 and events[0]["detail"].startswith("estimate: RecursionError")
    assert all(math.isfinite(t) for t in knee.torques)
    assert float(loop.rec["joint_pos_rad"][0]) == pytest.approx(0.2)  # sensors still recorded
