"""A controller whose ``activate`` keeps failing is retried on a back-off (red team, session 23).

Before: a slot whose controller could not be activated ran its fallback and tried the
activation again every tick, in the control thread: a failing model build that takes a few
milliseconds cost them every tick (at 1 kHz, the whole period, for both joints). The same
for a fallback that could not start, and for a standby slot stepping in for a two-joint
controller. Now the next try is ACTIVATE_RETRY_S of the loop's clock after a failure, the
wait doubling to ACTIVATE_RETRY_MAX_S; the fallback holds the joint in between; each failure
is one event that counts the failures in a row.

Lockstep with the loop's injected clock (``tick(i, t)``): the ticks asserted are where the
schedule's seconds fall at the configured rate, whatever the machine's speed. Also found and
fixed here: a standby slot that stepped in was activated again every tick (its state reset
each tick) while the two-joint controller stayed on its fallback.
"""

from __future__ import annotations

from typing import ClassVar

import pytest

from framework.config import load_config
from framework.config.base import StrictModel
from framework.controller import ControlInputs, Controller
from framework.loop import ControlLoop
from framework.registry import CONTROLLERS, Registry
from framework.signals import ControllerOutput, EstimatedState
from tests.conftest import CONFIGS


class LateConfig(StrictModel):
    fail_first: int = 0  # activate raises this many times, then starts (-1: never)
    fail_tries: tuple[int, ...] = ()  # or: these tries raise (counted from 1)
    torque_nm: float = 2.0
    update_raises_from: int = -1  # update raises from this update on (counted from 0; -1: never)


class LateStarter(Controller[LateConfig]):
    """Its ``activate`` raises ``fail_first`` times (a model build that is not ready yet)."""

    Config: ClassVar[type[StrictModel]] = LateConfig

    def __init__(self, config: LateConfig, slot: str) -> None:
        super().__init__(config, slot)
        self.activations = 0
        self.updates = 0

    def activate(self, state: EstimatedState) -> None:
        self.activations += 1
        if (self.config.fail_first < 0 or self.activations <= self.config.fail_first
                or self.activations in self.config.fail_tries):
            raise RuntimeError(f"model not built (try {self.activations})")

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        self.updates += 1
        if 0 <= self.config.update_raises_from < self.updates:
            raise RuntimeError("update boom")
        return self.output()

    def output(self) -> ControllerOutput:
        return ControllerOutput({self.slot: self.config.torque_nm})


class LatePair(LateStarter):
    """A two-joint controller that takes over the other slot."""

    takes_over_slots: ClassVar[bool] = True

    def commanded_joints(self) -> tuple[str, ...]:
        return ("knee", "ankle")

    def output(self) -> ControllerOutput:
        return ControllerOutput({"knee": 1.0, "ankle": 1.0})


def make_loop(overrides: list[str], name: str) -> ControlLoop:
    registry = Registry()
    registry.inject(CONTROLLERS, "late", LateStarter)
    registry.inject(CONTROLLERS, "late_pair", LatePair)
    config = load_config(CONFIGS / "bench_stand.yaml",
                         ["scheduler.realtime=false", f"telemetry.name={name}", *overrides], check_plugins=False)
    return ControlLoop.from_config(config, registry, telemetry=False)


def kinds(loop: ControlLoop) -> list[str]:
    return [e["kind"] for e in loop.events]


def run(loop: ControlLoop, ticks: int, ctrl: LateStarter) -> tuple[list[int], list[float], list[bool]]:
    """Step ``ticks`` ticks on the injected clock t = i * dt: the ticks at which ``ctrl`` was
    tried, and the knee's controller torque and fallback flag each tick."""
    tried, knee, fallback = [], [], []
    for i in range(ticks):
        before = ctrl.activations
        assert loop.tick(i, i * loop.dt, 0.0), f"the loop stopped at tick {i}: {loop.stop_reason}"
        if ctrl.activations != before:
            tried.append(i)
        knee.append(float(loop.rec["torque_ctrl_nm"][0]))
        fallback.append(bool(loop.rec["fallback_active"][0]))
    return tried, knee, fallback


def schedule_ticks(failures: int, rate_hz: int) -> list[int]:
    """The ticks of the tries: the first at tick 0, then each after its back-off (the
    decision's numbers: 0.5 s, doubling, at most 4 s)."""
    t, out = 0.0, [0]
    for n in range(1, failures + 1):
        t += min(0.5 * 2 ** (n - 1), 4.0)
        out.append(round(t * rate_hz))
    return out


def test_the_schedule_is_half_a_second_doubling_to_four() -> None:
    from framework.manager import ACTIVATE_RETRY_MAX_S, ACTIVATE_RETRY_S, ActivateRetry

    assert (ACTIVATE_RETRY_S, ACTIVATE_RETRY_MAX_S) == (0.5, 4.0)
    assert [ActivateRetry.delay_s(n) for n in range(1, 7)] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    # a controller that never starts: failure 1025 (~68 min of 4 s tries) and far beyond stay at
    # the cap (2.0 ** 1024 overflowed and failed the control stage every tick; review23)
    assert [ActivateRetry.delay_s(n) for n in (1025, 2000, 10**9)] == [4.0, 4.0, 4.0]


@pytest.mark.parametrize("rate_hz", [500, 1000])
def test_a_controller_that_starts_on_its_fourth_try_is_tried_on_the_back_off(
        rate_hz: int, telemetry_name: str) -> None:
    loop = make_loop(["controllers.knee.type=late", "controllers.knee.params={fail_first: 3, torque_nm: 2.0}",
                      "controllers.knee.alternatives=[]", "safety.restart_ramp_s=0",
                      f"scheduler.rate_hz={rate_hz}"], telemetry_name)
    late = loop.manager.slots["knee"].active
    assert isinstance(late, LateStarter)
    started = round(3.5 * rate_hz)  # tries at 0, 0.5, 1.5 s fail; 3.5 s starts
    tried, knee, fallback = run(loop, started + rate_hz // 10, late)
    assert tried == schedule_ticks(3, rate_hz) == [0, rate_hz // 2, round(1.5 * rate_hz), started]
    # before: tried every tick (the first 3 ticks fail, the 4th starts): [0, 1, 2, 3]
    assert late.updates == len(knee) - started  # never run before it started
    # in between the fallback commanded (joint_pd kp 0, kd 3: a damper, not the primary's 2 N m)
    assert all(fallback[:started]) and not any(fallback[started:])
    assert 2.0 not in knee[:started] and set(knee[started:]) == {2.0}
    failed = [e for e in loop.events if e["kind"] == "activate_failed"]
    assert [e["t"] for e in failed] == [round(i / rate_hz, 6) for i in tried[:3]]
    assert "next try in 0.5 s (RuntimeError: model not built (try 1))" in failed[0]["detail"]
    assert "again (failure 2 in a row)" in failed[1]["detail"] and "next try in 1 s" in failed[1]["detail"]
    assert "again (failure 3 in a row)" in failed[2]["detail"] and "next try in 2 s" in failed[2]["detail"]
    assert kinds(loop).count("fallback") == 1 and kinds(loop).count("fallback_cleared") == 1
    assert "stage_failed" not in kinds(loop)


def test_a_controller_that_never_starts_costs_a_try_per_back_off_not_per_tick(telemetry_name: str) -> None:
    loop = make_loop(["controllers.knee.type=late", "controllers.knee.params={fail_first: -1}",
                      "controllers.knee.alternatives=[]", "safety.restart_ramp_s=0"], telemetry_name)
    late = loop.manager.slots["knee"].active
    assert isinstance(late, LateStarter)
    tried, _, fallback = run(loop, 12_000, late)  # 12 s at 1 kHz
    # 0, 0.5, 1.5, 3.5, 7.5, 11.5 s: six tries and six events in 12 000 ticks (before: 12 000 of each)
    assert tried == [0, 500, 1500, 3500, 7500, 11500]
    assert kinds(loop).count("activate_failed") == 6 and all(fallback)
    assert "failure 6 in a row" in [e for e in loop.events if e["kind"] == "activate_failed"][-1]["detail"]


def test_a_fallback_that_cannot_start_is_retried_on_the_back_off(telemetry_name: str) -> None:
    loop = make_loop(["controllers.knee.type=late", "controllers.knee.params={update_raises_from: 0}",
                      "controllers.knee.alternatives=[]", "safety.restart_ramp_s=0",
                      "controllers.knee.fallback={type: late, params: {fail_first: 2, torque_nm: -1.5}}"],
                     telemetry_name)
    fallback = loop.manager.slots["knee"].fallback
    assert isinstance(fallback, LateStarter)
    tried, knee, flags = run(loop, 1600, fallback)
    assert tried == [0, 500, 1500]  # before: every tick ([0, 1, 2])
    assert set(knee[:1500]) == {0.0} and set(knee[1500:]) == {-1.5}  # zero torque until it started
    assert all(flags)
    assert kinds(loop).count("activate_failed") == 2
    assert kinds(loop).count("fallback_failed") == 1  # the edge only, as before


def _pair_overrides(knee_params: str) -> list[str]:
    return ["controllers.order=[ankle, knee]", "controllers.ankle.type=late_pair",
            "controllers.ankle.params={fail_first: -1}",
            "controllers.ankle.fallback={type: joint_pd, params: {kp_nm_rad: 60.0, kd_nm_s_rad: 2.0}}",
            "controllers.knee.type=late", f"controllers.knee.params={knee_params}",
            "controllers.knee.alternatives=[]", "safety.restart_ramp_s=0"]


def test_a_slot_that_stepped_in_is_activated_once_not_every_tick(telemetry_name: str) -> None:
    loop = make_loop(_pair_overrides("{torque_nm: 2.0}"), telemetry_name)
    knee = loop.manager.slots["knee"].active
    assert isinstance(knee, LateStarter)
    tried, torques, _ = run(loop, 200, knee)
    # activated by the first tick's activation (the pair cannot start: the knee steps in, live)
    assert tried == [0] and knee.activations == 1  # before: 200, its state reset every tick
    assert knee.updates == 200 and set(torques) == {2.0}


def test_a_slot_that_cannot_start_at_the_first_tick_is_retried_on_the_back_off(telemetry_name: str) -> None:
    # the pair cannot start and neither can the knee, at first: it runs its own fallback
    loop = make_loop(_pair_overrides("{fail_first: 2, torque_nm: 2.0}"), telemetry_name)
    knee = loop.manager.slots["knee"].active
    assert isinstance(knee, LateStarter)
    tried, torques, flags = run(loop, 1600, knee)
    assert tried == [0, 500, 1500]  # before: every tick
    assert 2.0 not in torques[:1500] and set(torques[1500:]) == {2.0}
    assert all(flags[:1500]) and not any(flags[1500:])  # the knee's fallback held it in between


def test_a_standby_slot_stepping_in_that_cannot_start_is_retried_on_the_back_off(telemetry_name: str) -> None:
    # the pair runs 10 ticks, then fails: the knee (standing by, started at the first tick)
    # steps in, and its activation fails twice (tries 2 and 3), then starts
    loop = make_loop(["controllers.order=[ankle, knee]", "controllers.ankle.type=late_pair",
                      "controllers.ankle.params={update_raises_from: 10}",
                      "controllers.ankle.fallback={type: joint_pd, params: {kp_nm_rad: 60.0, kd_nm_s_rad: 2.0}}",
                      "controllers.knee.type=late", "controllers.knee.params={fail_tries: [2, 3], torque_nm: 2.0}",
                      "controllers.knee.alternatives=[]", "safety.restart_ramp_s=0"], telemetry_name)
    knee = loop.manager.slots["knee"].active
    assert isinstance(knee, LateStarter)
    tried, torques, flags = run(loop, 1700, knee)
    assert tried == [0, 10, 510, 1510]  # before: [0, 10, 11, 12]
    assert set(torques[:10]) == {1.0}  # the pair's knee torque
    assert 2.0 not in torques[10:1510] and set(torques[1510:]) == {2.0}
    assert all(flags[10:1510]) and not any(flags[1510:])
    assert kinds(loop).count("activate_failed") == 2
