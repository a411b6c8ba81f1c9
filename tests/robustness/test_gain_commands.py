"""Gain changes (``set_params``) from outside: a flood, a change meant for another controller,
a change racing a swap (red team, session 22).

Before: every ``set_params`` started its own thread in the control process to build the new
controller (a flood of 200 built up to 64 at once, each a Pinocchio model and a CARE solve for
the ID-CLF-QP); the command's ``type`` (the controller the gains were checked against) was
ignored, so gains checked against one controller's bounds were applied to whatever the slot ran;
and a gain change finishing after a swap silently swapped the slot back.

Real parts: the mailbox's Unix sockets from another client, the loop stepped in lockstep.
"""

from __future__ import annotations

import threading
from typing import ClassVar

from framework.config import load_config
from framework.config.base import StrictModel, bounded
from framework.controller import ControlInputs, Controller, ControllerContext
from framework.loop import ControlLoop
from framework.registry import CONTROLLERS, Registry
from framework.signals import ControllerOutput
from framework.telemetry import MailboxClient, MailboxError
from tests.conftest import CONFIGS
from tests.waiting import wait_until


class SlowConfig(StrictModel):
    gain: float = bounded(1.0, ge=0.0, le=1000.0)
    other: float = bounded(0.0, ge=0.0, le=1000.0)


class SlowBuild(Controller[SlowConfig]):
    """``configure`` takes as long as the test says (a model build), and counts overlaps."""

    Config: ClassVar[type[StrictModel]] = SlowConfig
    gate = threading.Event()
    lock = threading.Lock()
    building = 0
    most_at_once = 0
    builds = 0

    def configure(self, context: ControllerContext) -> None:
        cls = type(self)
        with cls.lock:
            cls.building += 1
            cls.builds += 1
            cls.most_at_once = max(cls.most_at_once, cls.building)
        try:
            cls.gate.wait(30)
        finally:
            with cls.lock:
                cls.building -= 1

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        return ControllerOutput({self.slot: 0.01 * self.config.gain})


def make_loop(name: str, overrides: list[str] = ()) -> ControlLoop:  # type: ignore[assignment]
    registry = Registry()
    registry.inject(CONTROLLERS, "slow", SlowBuild)
    config = load_config(CONFIGS / "bench_stand.yaml",
                         ["scheduler.realtime=false", f"telemetry.name={name}", "controllers.knee.type=slow",
                          "controllers.knee.params={}", "controllers.swap_ramp_s=0", *overrides],
                         check_plugins=False)
    return ControlLoop.from_config(config, registry, telemetry=True)


def answers(loop: ControlLoop, ids: list[str]) -> dict[str, str]:
    return {e["ref"]: e["kind"] for e in loop.events if e.get("ref") in ids}


def test_a_flood_of_gain_changes_is_one_build_at_a_time_and_the_last_wins(telemetry_name: str) -> None:
    SlowBuild.gate.set()
    loop = make_loop(telemetry_name)  # configure ran at load
    SlowBuild.gate.clear()
    SlowBuild.most_at_once = SlowBuild.builds = 0
    client = MailboxClient(telemetry_name, retry_s=0.0)
    loop.hal.start()
    try:
        tick = 0
        ids: list[str] = []
        for k in range(200):  # bounded: 200 commands, as fast as the socket takes them
            while True:
                try:
                    ids.append(client.send("set_params", who="flood", slot="knee", params={"gain": float(k)},
                                           type="slow"))
                    break
                except MailboxError:  # the kernel queue is full: the loop drains it on its tick
                    assert loop.tick(tick, tick * loop.dt, 0.0)
                    tick += 1
        for _ in range(5):  # every command read; none built yet (the gate holds the build)
            assert loop.tick(tick, tick * loop.dt, 0.0)
            tick += 1
        # session 23: a gain change is answered with its outcome, not when it is queued
        assert answers(loop, ids) == {}
        assert SlowBuild.most_at_once == 1  # before: dozens of builds at once in the control process
        SlowBuild.gate.set()
        wait_until(lambda: not loop.manager._builders)

        def applied() -> bool:
            nonlocal tick
            loop.tick(tick, tick * loop.dt, 0.0)
            tick += 1
            return len(answers(loop, ids)) == len(ids)

        wait_until(applied)
        assert set(answers(loop, ids).values()) == {"command_applied"}  # all valid: merged, all applied
        assert loop.manager.slots["knee"].active.config.gain == 199.0  # type: ignore[attr-defined]
        assert SlowBuild.builds <= 3  # the one in flight, then the newest (never one per command)
    finally:
        SlowBuild.gate.set()
        client.close()
        loop.hal.stop()
        loop.close()


def test_gains_for_another_controller_are_refused_naming_both(telemetry_name: str) -> None:
    SlowBuild.gate.set()
    loop = make_loop(telemetry_name)
    client = MailboxClient(telemetry_name, retry_s=30.0)
    loop.hal.start()
    try:
        cid = client.send("set_params", who="x", slot="knee", params={"kp_nm_rad": 500.0}, type="joint_pd")
        loop.tick(0, 0.0, 0.0)
        answer = next(e for e in loop.events if e.get("ref") == cid)
        assert answer["kind"] == "command_rejected"
        assert "parameters for 'joint_pd', but slot 'knee' runs 'slow'" in answer["detail"]
        assert not loop.manager._builders and loop.manager.slots["knee"].pending_params is None
    finally:
        client.close()
        loop.hal.stop()
        loop.close()


def test_a_gain_change_finishing_after_a_swap_does_not_swap_back(telemetry_name: str) -> None:
    SlowBuild.gate.set()
    loop = make_loop(telemetry_name)
    SlowBuild.gate.clear()
    loop.hal.start()
    try:
        assert loop.manager.request_params("knee", {"gain": 5.0}, "x", "slow") is None
        assert loop.manager.request_swap("knee", "zero_torque", "x") is None
        loop.tick(0, 0.0, 0.0)
        assert loop.manager.slots["knee"].active_name == "zero_torque"
        SlowBuild.gate.set()
        wait_until(lambda: not loop.manager._builders)
        for i in range(1, 5):
            loop.tick(i, i * loop.dt, 0.0)
        assert loop.manager.slots["knee"].active_name == "zero_torque"  # before: back to "slow"
        refused = [e for e in loop.events if e["kind"] == "params_rejected"]
        assert len(refused) == 1 and "swapped out for zero_torque" in refused[0]["detail"]
        assert "swap" in [e["kind"] for e in loop.events]
        # the refused change must not come back merged into the next one (review22b: it did)
        assert loop.manager.request_swap("knee", "slow", "x") is None
        loop.tick(5, 5 * loop.dt, 0.0)
        assert loop.manager.slots["knee"].active_name == "slow"
        assert loop.manager.request_params("knee", {"other": 3.0}, "x", "slow") is None
        ticks = iter(range(6, 100_000))

        def applied() -> bool:
            i = next(ticks)
            loop.tick(i, i * loop.dt, 0.0)
            return bool(loop.manager.slots["knee"].active.config.other == 3.0)  # type: ignore[attr-defined]

        wait_until(applied)
        assert loop.manager.slots["knee"].active.config.gain == 1.0  # type: ignore[attr-defined]  # not 5.0
    finally:
        SlowBuild.gate.set()
        loop.hal.stop()
        loop.close()


def test_gain_changes_merge_field_by_field(telemetry_name: str) -> None:
    SlowBuild.gate.set()
    loop = make_loop(telemetry_name)
    SlowBuild.gate.clear()
    loop.hal.start()
    try:
        assert loop.manager.request_params("knee", {"gain": 5.0}, "x") is None
        assert loop.manager.request_params("knee", {"other": 7.0}, "x") is None  # queued behind the build
        SlowBuild.gate.set()
        ticks = iter(range(100_000))

        def merged() -> bool:
            i = next(ticks)
            loop.tick(i, i * loop.dt, 0.0)
            return not loop.manager._builders and loop.manager.slots["knee"].active.config.other == 7.0  # type: ignore[attr-defined]

        wait_until(merged)
        config = loop.manager.slots["knee"].active.config
        assert (config.gain, config.other) == (5.0, 7.0)  # type: ignore[attr-defined]
    finally:
        SlowBuild.gate.set()
        loop.hal.stop()
        loop.close()
