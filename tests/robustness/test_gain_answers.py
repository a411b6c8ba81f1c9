"""A gain change is answered when it is applied or refused, not when it is queued (red team,
session 23).

Found: ``set_params`` only validates the new gains against the controller's ``Config`` in the
tick; the new instance is built (``configure``: a model build, a CARE solve) in a worker and
activated at a later tick. The loop answered ``command_applied`` at once, so a change that the
build or the activation then refused (a ``params_rejected`` event naming no command) was
"applied" for the dashboard, which showed the refused gains as the controller's. Now the
loop answers a queued gain change only with its outcome: ``command_applied`` in the tick the
new gains take control, ``command_rejected`` naming why (cannot be built, could not be
activated, swapped out, the run ended); changes merged into one build share its outcome.

Real parts: the mailbox's Unix sockets from a real client, the loop stepped in lockstep, the
build in its real worker thread (held by a gate the test opens).
"""

from __future__ import annotations

import threading
from typing import ClassVar

from framework.config import load_config
from framework.config.base import StrictModel, bounded
from framework.controller import ControlInputs, Controller, ControllerContext
from framework.loop import ControlLoop
from framework.registry import CONTROLLERS, Registry
from framework.signals import ControllerOutput, EstimatedState
from framework.telemetry import MailboxClient
from tests.conftest import CONFIGS
from tests.waiting import wait_until

CANNOT_BUILD = 666.0  # configure raises (a model that cannot be built with this gain)
CANNOT_START = 777.0  # activate raises


class PickyConfig(StrictModel):
    gain: float = bounded(1.0, ge=0.0, le=1000.0)


class Picky(Controller[PickyConfig]):
    Config: ClassVar[type[StrictModel]] = PickyConfig
    gate = threading.Event()  # the build waits for the test

    def configure(self, context: ControllerContext) -> None:
        assert type(self).gate.wait(30), "the test never opened the build gate"
        if self.config.gain == CANNOT_BUILD:
            raise ValueError(f"no model for gain {self.config.gain}")

    def activate(self, state: EstimatedState) -> None:
        if self.config.gain == CANNOT_START:
            raise RuntimeError("cannot start with this gain")

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        return ControllerOutput({self.slot: 0.001 * self.config.gain})


class Stubborn(Picky):
    """A swap target whose ``activate`` always raises."""

    def activate(self, state: EstimatedState) -> None:
        raise RuntimeError("stubborn")


class Stepper:
    """The loop in lockstep, with a real mailbox client."""

    def __init__(self, name: str) -> None:
        registry = Registry()
        registry.inject(CONTROLLERS, "picky", Picky)
        registry.inject(CONTROLLERS, "stubborn", Stubborn)
        config = load_config(CONFIGS / "bench_stand.yaml",
                             ["scheduler.realtime=false", f"telemetry.name={name}", "controllers.knee.type=picky",
                              "controllers.knee.params={}", "controllers.swap_ramp_s=0",
                              "controllers.knee.alternatives=[{type: zero_torque}, {type: stubborn}]"],
                             check_plugins=False)
        Picky.gate.set()
        self.loop = ControlLoop.from_config(config, registry, telemetry=True)  # configure ran at load
        Picky.gate.clear()
        self.client = MailboxClient(name, retry_s=30.0)
        self.tick = 0
        self.loop.hal.start()

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            assert self.loop.tick(self.tick, self.tick * self.loop.dt, 0.0)
            self.tick += 1

    def gains(self, gain: float) -> str:
        return self.client.send("set_params", who="olivia", slot="knee", params={"gain": gain}, type="picky")

    def answer(self, cid: str) -> dict[str, object] | None:
        return next((e for e in self.loop.events if e.get("ref") == cid), None)

    def until_answered(self, cid: str) -> dict[str, object]:
        def answered() -> dict[str, object] | None:
            self.step()
            return self.answer(cid)
        return wait_until(answered)

    def gain(self) -> float:
        return float(self.loop.manager.slots["knee"].active.config.gain)  # type: ignore[attr-defined]

    def close(self) -> None:
        Picky.gate.set()
        self.client.close()
        self.loop.hal.stop()
        self.loop.close()


def test_a_change_the_build_refuses_is_answered_rejected(telemetry_name: str) -> None:
    run = Stepper(telemetry_name)
    try:
        cid = run.gains(CANNOT_BUILD)  # inside the Config's bounds: the tick's check passes
        run.step(5)
        assert run.answer(cid) is None  # before: command_applied here, before the build ran
        Picky.gate.set()
        answer = run.until_answered(cid)
        assert answer["kind"] == "command_rejected", answer
        assert answer["detail"] == f"{cid} set_params: cannot be built: no model for gain 666.0"
        assert answer["source"] == "olivia" and run.gain() == 1.0
        refused = [e for e in run.loop.events if e["kind"] == "params_rejected"]
        assert len(refused) == 1 and "version 1" in str(refused[0]["detail"])
    finally:
        run.close()


def test_a_change_is_answered_applied_in_the_tick_it_takes_control(telemetry_name: str) -> None:
    run = Stepper(telemetry_name)
    try:
        cid = run.gains(40.0)
        run.step(5)
        assert run.answer(cid) is None and run.gain() == 1.0  # queued, being built: not applied
        Picky.gate.set()
        answer = run.until_answered(cid)
        assert answer["kind"] == "command_applied" and answer["detail"] == f"{cid} set_params"
        assert run.gain() == 40.0
        applied = next(e for e in run.loop.events if e["kind"] == "params_applied")
        assert applied["t"] == answer["t"] and "(version 1)" in str(applied["detail"])
        assert float(run.loop.rec["torque_ctrl_nm"][0]) == 0.001 * 40.0  # that tick ran the new gains
    finally:
        run.close()


def test_a_change_that_cannot_be_activated_is_answered_rejected(telemetry_name: str) -> None:
    run = Stepper(telemetry_name)
    try:
        Picky.gate.set()
        cid = run.gains(CANNOT_START)
        answer = run.until_answered(cid)
        assert answer["kind"] == "command_rejected"  # before: command_applied
        assert "could not be activated (RuntimeError: cannot start with this gain)" in str(answer["detail"])
        assert run.gain() == 1.0
    finally:
        run.close()


def test_a_change_swapped_out_before_it_applied_is_answered_rejected(telemetry_name: str) -> None:
    run = Stepper(telemetry_name)
    try:
        cid = run.gains(50.0)
        run.step(2)
        swap = run.client.send("swap", who="olivia", slot="knee", type="zero_torque")
        run.step(2)
        assert (run.answer(swap) or {}).get("kind") == "command_applied"  # a swap is applied in its tick
        Picky.gate.set()
        answer = run.until_answered(cid)
        assert answer["kind"] == "command_rejected"
        assert "the change was for picky, which was swapped out for zero_torque" in str(answer["detail"])
    finally:
        run.close()


def test_merged_changes_share_their_build_and_the_run_end_answers_the_rest(telemetry_name: str) -> None:
    run = Stepper(telemetry_name)
    try:
        first = run.gains(10.0)
        run.step(2)  # the first is being built (held); the next two are merged into the next build
        second, third = run.gains(20.0), run.gains(30.0)
        run.step(2)
        Picky.gate.set()
        for cid in (first, second, third):
            assert run.until_answered(cid)["kind"] == "command_applied"
        assert run.gain() == 30.0
        Picky.gate.clear()
        last = run.gains(40.0)
        run.step(3)
        run.loop.manager.deactivate()  # the run ends with that build still held (as ControlLoop.run ends)
        run.loop._publish_events(run.tick * run.loop.dt)
        answer = run.answer(last)
        assert answer is not None and answer["kind"] == "command_rejected"
        assert "the run ended before it was applied" in str(answer["detail"])
    finally:
        run.close()


def test_a_swap_is_answered_with_its_outcome(telemetry_name: str) -> None:
    """The same for swaps (applied between ticks, in the tick that reads them): a swap whose
    controller cannot be activated was answered ``command_applied``, then ``swap_failed``."""
    run = Stepper(telemetry_name)
    try:
        Picky.gate.set()
        refused = run.client.send("swap", who="olivia", slot="knee", type="stubborn")
        run.step()
        answer = run.answer(refused)
        assert answer is not None and answer["kind"] == "command_rejected", answer  # before: command_applied
        assert answer["detail"] == f"{refused} swap: stubborn could not be activated (RuntimeError: stubborn)"
        assert run.loop.manager.slots["knee"].active_name == "picky"
        first = run.client.send("swap", who="olivia", slot="knee", type="stubborn")
        second = run.client.send("swap", who="olivia", slot="knee", type="zero_torque")
        run.step()  # both read in one tick: the later one wins
        assert (run.answer(first) or {}).get("kind") == "command_rejected"
        assert "replaced by a later swap to zero_torque" in str((run.answer(first) or {}).get("detail"))
        assert (run.answer(second) or {}).get("kind") == "command_applied"
        assert run.loop.manager.slots["knee"].active_name == "zero_torque"
    finally:
        run.close()
