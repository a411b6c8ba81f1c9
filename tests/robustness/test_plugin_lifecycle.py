"""A controller plugin whose ``activate`` or ``deactivate`` raises (red team, session 22).

Before: a swap away from a controller whose ``deactivate`` raised failed the control stage
every tick of the ramp's end (the ramp was never cleared) and stopped the run after 25 ticks;
a fallback whose ``activate`` raised did the same while the primary failed; a swap to a
controller whose ``activate`` raised zeroed every joint for a tick; and a ``deactivate`` that
raised at the end of the run lost the summary. Now each is an event, the slot keeps a safe
torque, the other slot is untouched and the run completes.

Real parts: the stand-in HAL, the real loop, manager and safety layer, stepped in lockstep;
"untouched" is shown against a twin run without the faulty plugin (same seeds, same ticks).
"""

from __future__ import annotations

from typing import ClassVar

import pytest

from framework.config import load_config
from framework.config.base import StrictModel
from framework.controller import ControlInputs, Controller
from framework.loop import ControlLoop
from framework.manager import ControllerLoadError
from framework.registry import CONTROLLERS, Registry
from framework.signals import ControllerOutput, EstimatedState
from tests.conftest import CONFIGS


class FaultyConfig(StrictModel):
    raise_in: str = ""  # init | activate | deactivate | update
    torque_nm: float = 1.0
    fail_ticks: tuple[int, int] = (0, 0)  # update raises on ticks [a, b) (counted from 0)


class Faulty(Controller[FaultyConfig]):
    Config: ClassVar[type[StrictModel]] = FaultyConfig

    def __init__(self, config: FaultyConfig, slot: str) -> None:
        super().__init__(config, slot)
        if config.raise_in == "init":
            raise RuntimeError("init boom")
        self.ticks = 0
        self.activations = 0
        self.deactivations = 0

    def activate(self, state: EstimatedState) -> None:
        self.activations += 1
        if self.config.raise_in == "activate":
            raise RuntimeError("activate boom")

    def deactivate(self) -> None:
        self.deactivations += 1
        if self.config.raise_in == "deactivate":
            raise RuntimeError("deactivate boom")

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        self.ticks += 1
        low, high = self.config.fail_ticks
        if self.config.raise_in == "update" or low <= self.ticks - 1 < high:
            raise RuntimeError("update boom")
        return ControllerOutput({self.slot: self.config.torque_nm})


class FaultyPair(Faulty):
    """A two-joint controller (it takes over the other slot, as knee_ankle_id_clf_qp does)."""

    takes_over_slots: ClassVar[bool] = True

    def commanded_joints(self) -> tuple[str, ...]:
        return ("knee", "ankle")

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        return ControllerOutput({"knee": 1.0, "ankle": 1.0})


def make_loop(overrides: list[str], name: str) -> ControlLoop:
    registry = Registry()
    registry.inject(CONTROLLERS, "faulty", Faulty)
    registry.inject(CONTROLLERS, "faulty_pair", FaultyPair)
    config = load_config(CONFIGS / "bench_stand.yaml",
                         ["scheduler.realtime=false", f"telemetry.name={name}", *overrides], check_plugins=False)
    return ControlLoop.from_config(config, registry, telemetry=False)


def step(loop: ControlLoop, start: int, stop: int) -> list[tuple[float, float]]:
    """(knee, ankle) torque written each tick; fails if the loop asks to stop."""
    out = []
    for i in range(start, stop):
        assert loop.tick(i, i * loop.dt, 0.0), f"the loop stopped at tick {i}: {loop.stop_reason}"
        out.append((float(loop.rec["torque_cmd_nm"][0]), float(loop.rec["torque_cmd_nm"][1])))
    return out


def kinds(loop: ControlLoop) -> list[str]:
    return [e["kind"] for e in loop.events]


def test_swap_away_from_a_controller_whose_deactivate_raises(telemetry_name: str) -> None:
    loop = make_loop(["controllers.knee.type=faulty", "controllers.knee.params={raise_in: deactivate}",
                      "controllers.swap_ramp_s=0.01"], telemetry_name)
    step(loop, 0, 5)
    assert loop.manager.request_swap("knee", "zero_torque", "tester") is None
    torques = step(loop, 5, 200)  # the 10 ms ramp ends at tick 15; before: controlled stop at 40
    assert "stage_failed" not in kinds(loop) and kinds(loop).count("deactivate_failed") == 1
    assert loop.manager.slots["knee"].ramp is None and loop.manager.slots["knee"].active_name == "zero_torque"
    assert torques[-1][0] == 0.0  # the swap took effect


def test_swap_to_a_controller_whose_activate_raises_keeps_the_slot_and_the_other_joint(
        telemetry_name: str) -> None:
    alternatives = "controllers.knee.alternatives=[{type: faulty, params: {raise_in: activate}}]"
    loop = make_loop([alternatives], telemetry_name)
    twin = make_loop([alternatives], telemetry_name + "b")
    step(loop, 0, 20)
    step(twin, 0, 20)
    assert loop.manager.request_swap("knee", "faulty", "tester") is None
    assert step(loop, 20, 60) == step(twin, 20, 60)  # both joints exactly as without the request
    failed = [e for e in loop.events if e["kind"] == "swap_failed"]
    assert len(failed) == 1 and "activate boom" in failed[0]["detail"] and "joint_pd stays" in failed[0]["detail"]
    assert "stage_failed" not in kinds(loop) and loop.manager.slots["knee"].active_name == "joint_pd"


def test_a_fallback_whose_activate_raises_gives_zero_torque_not_a_stop(telemetry_name: str) -> None:
    loop = make_loop(["controllers.knee.type=faulty", "controllers.knee.params={raise_in: update}",
                      "controllers.knee.alternatives=[]",
                      "controllers.knee.fallback={type: faulty, params: {raise_in: activate}}"], telemetry_name)
    twin = make_loop([], telemetry_name + "b")
    torques = step(loop, 0, 100)  # before: control stage failed every tick, controlled stop at 25
    assert all(knee == 0.0 for knee, _ in torques)
    assert [a for _, a in torques] == [a for _, a in step(twin, 0, 100)]  # the ankle never noticed
    assert kinds(loop).count("fallback") == 1 and kinds(loop).count("fallback_failed") == 1
    assert "fallback could not be activated: RuntimeError: activate boom" in next(
        e["detail"] for e in loop.events if e["kind"] == "fallback_failed")
    assert "stage_failed" not in kinds(loop)
    # tried once in these 0.1 s, never run: the next try is 0.5 s on (session 23: the back-off;
    # it was every tick)
    assert loop.manager.slots["knee"].fallback.activations == 1


def test_leaving_a_fallback_whose_deactivate_raises_gives_control_back(telemetry_name: str) -> None:
    loop = make_loop(["controllers.knee.type=faulty", "controllers.knee.params={fail_ticks: [5, 8], torque_nm: 2.0}",
                      "controllers.knee.alternatives=[]", "safety.restart_ramp_s=0",
                      "controllers.knee.fallback={type: faulty, params: {raise_in: deactivate, torque_nm: -1.0}}"],
                     telemetry_name)
    step(loop, 0, 60)
    slot = loop.manager.slots["knee"]
    assert not slot.fallback_active  # before: back on the fallback every tick after it recovered
    assert kinds(loop).count("fallback") == 1 and kinds(loop).count("fallback_cleared") == 1
    assert kinds(loop).count("deactivate_failed") == 1
    assert float(loop.rec["torque_ctrl_nm"][0]) == 2.0  # the primary's own torque


def test_a_deactivate_that_raises_at_the_end_still_gives_the_summary(telemetry_name: str) -> None:
    loop = make_loop(["controllers.knee.type=faulty", "controllers.knee.params={raise_in: deactivate}",
                      "controllers.knee.alternatives=[]"], telemetry_name)
    summary = loop.run(max_ticks=20)  # before: the RuntimeError escaped run(), no summary
    assert summary["ticks"] == 20 and summary["stop_reason"] == "completed"
    failed = [e for e in summary["safety_events"] if e["kind"] == "deactivate_failed"]
    assert len(failed) == 1 and "Faulty.deactivate raised RuntimeError: deactivate boom" in failed[0]["detail"]
    assert not loop.hal.joints["knee"].enabled  # the drives were still stopped


@pytest.mark.parametrize("ramp", ["0", "0.01"])
def test_a_swap_during_a_ramp_deactivates_the_one_ramped_out(ramp: str, telemetry_name: str) -> None:
    loop = make_loop([f"controllers.swap_ramp_s={ramp}",
                      "controllers.knee.alternatives=[{type: faulty}, {type: zero_torque}]"], telemetry_name)
    step(loop, 0, 5)
    first = loop.manager.slots["knee"].candidates["faulty"]
    assert loop.manager.request_swap("knee", "faulty", "t") is None
    step(loop, 5, 7)
    assert loop.manager.request_swap("knee", "zero_torque", "t") is None
    step(loop, 7, 40)
    assert isinstance(first, Faulty) and first.activations == 1 and first.deactivations == 1
    assert loop.manager.slots["knee"].ramp is None


def test_a_controller_whose_activate_raises_at_the_first_tick_runs_its_fallback(telemetry_name: str) -> None:
    loop = make_loop(["controllers.knee.type=faulty", "controllers.knee.params={raise_in: activate}",
                      "controllers.knee.alternatives=[]", "safety.restart_ramp_s=0"], telemetry_name)
    twin = make_loop([], telemetry_name + "b")
    torques = step(loop, 0, 100)  # before: the control stage failed every tick, controlled stop at 25
    assert [a for _, a in torques] == [a for _, a in step(twin, 0, 100)]  # the ankle never noticed
    assert kinds(loop).count("activate_failed") == 1 and kinds(loop).count("fallback") == 1
    assert "stage_failed" not in kinds(loop) and bool(loop.rec["fallback_active"][0])
    faulty = loop.manager.slots["knee"].active
    assert isinstance(faulty, Faulty) and faulty.ticks == 0  # never run unstarted
    # the fallback (joint_pd kp 0, kd 3) holds the knee: -3 qd
    assert float(loop.rec["torque_ctrl_nm"][0]) == -3.0 * float(loop.rec["joint_vel_rad_s"][0])


def test_a_controller_whose_init_raises_is_one_load_error_naming_it(telemetry_name: str) -> None:
    with pytest.raises(ControllerLoadError) as err:  # before: the RuntimeError itself (a traceback)
        make_loop(["controllers.knee.type=faulty", "controllers.knee.params={raise_in: init}",
                   "controllers.knee.alternatives=[]"], telemetry_name)
    assert "controllers.knee (faulty): cannot be built: RuntimeError: init boom" in str(err.value)


def test_a_two_joint_controller_that_cannot_start_hands_over_to_the_pair(telemetry_name: str) -> None:
    ankle = "{type: joint_pd, params: {kp_nm_rad: 60.0, kd_nm_s_rad: 2.0, setpoint_rad: 0.0}}"
    loop = make_loop(["controllers.order=[ankle, knee]", "controllers.ankle.type=faulty_pair",
                      "controllers.ankle.params={raise_in: activate}", f"controllers.ankle.fallback={ankle}",
                      "safety.restart_ramp_s=0"], telemetry_name)
    twin = make_loop(["controllers.order=[ankle, knee]", "safety.restart_ramp_s=0"], telemetry_name + "b")
    # the ankle's fallback runs the ankle and the knee slot steps in: both joints as the plain pair
    assert step(loop, 0, 100) == step(twin, 0, 100)
    assert kinds(loop).count("activate_failed") == 1 and "fallback_failed" not in kinds(loop)
    assert "stage_failed" not in kinds(loop)
