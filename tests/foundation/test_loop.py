"""Controller contract in the loop: same-tick fallback, claims, swaps with a
ramp, e-stop through the mailbox from another process, determinism."""

from __future__ import annotations

import itertools
import math
import multiprocessing as mp
import time
from typing import ClassVar

import numpy as np
import pytest

from framework.config import load_config
from framework.config.base import StrictModel
from framework.controller import ControlInputs, Controller
from framework.loop import ControlLoop
from framework.manager import ControllerLoadError
from framework.registry import CONTROLLERS, Registry
from framework.safety import SafetyFlag
from framework.signals import ControllerOutput
from framework.telemetry import MailboxClient, TelemetryReader, decode_event
from tests.conftest import CONFIGS


class ExplodeConfig(StrictModel):
    explode_at_tick: int = 5
    mode: str = "raise"


class Exploding(Controller):
    """Works, then fails at a given tick (raise or NaN)."""

    Config: ClassVar[type[StrictModel]] = ExplodeConfig

    def __init__(self, config: StrictModel, slot: str) -> None:
        super().__init__(config, slot)
        self.ticks = 0

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        self.ticks += 1
        if self.ticks >= self.config.explode_at_tick:  # type: ignore[attr-defined]
            if self.config.mode == "raise":  # type: ignore[attr-defined]
                raise RuntimeError("boom")
            return ControllerOutput({self.slot: math.nan})
        return ControllerOutput({self.slot: 7.0})


class AnkleGrabber(Controller):
    def commanded_joints(self) -> tuple[str, ...]:
        return ("knee", "ankle")

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        return ControllerOutput({"knee": 0.0, "ankle": 0.0})


def registry() -> Registry:
    reg = Registry()
    reg.inject(CONTROLLERS, "exploding", Exploding)
    reg.inject(CONTROLLERS, "grabber", AnkleGrabber)
    return reg


def make_loop(overrides: list[str], name: str, telemetry: bool = False) -> ControlLoop:
    config = load_config(CONFIGS / "bench_stand.yaml",
                         ["scheduler.realtime=false", f"telemetry.name={name}", *overrides], check_plugins=False)
    return ControlLoop.from_config(config, registry(), telemetry=telemetry)


@pytest.mark.parametrize("mode", ["raise", "nan"])
def test_failing_controller_replaced_by_fallback_in_same_tick(mode: str, telemetry_name: str) -> None:
    loop = make_loop(["controllers.knee.type=exploding", f"controllers.knee.params={{explode_at_tick: 5, mode: {mode}}}",
                      "controllers.knee.alternatives=[]",
                      "controllers.knee.fallback={type: joint_pd, params: {kp_nm_rad: 0.0, kd_nm_s_rad: 3.0}}",
                      "safety.torque_rate_limit_nm_s=1e5", "safety.restart_ramp_s=0"], telemetry_name)
    torques = []
    for i in range(8):
        loop.tick(i, i * loop.dt, 0.0)
        torques.append(float(loop.rec["torque_cmd_nm"][0]))
        if i == 4:
            # the very tick the controller failed: fallback output already written, flagged
            assert loop.rec["fallback_active"][0] == 1
            assert loop.rec["safety_flags"] & SafetyFlag.FALLBACK
            qd = float(loop.rec["joint_vel_rad_s"][0])
            assert torques[-1] == pytest.approx(-3.0 * qd, abs=1e-12)
    assert torques[:4] == [7.0] * 4
    kinds = [e for e in loop.events if e["kind"] == "fallback"]
    assert len(kinds) == 1 and ("boom" in kinds[0]["detail"] or "non-finite" in kinds[0]["detail"])
    assert kinds[0]["t"] == pytest.approx(4 * loop.dt)


def test_two_controllers_claiming_one_joint_rejected_at_load(telemetry_name: str) -> None:
    with pytest.raises(ControllerLoadError) as err:
        make_loop(["controllers.knee.type=grabber", "controllers.knee.params={}", "controllers.knee.alternatives=[]"], telemetry_name)
    assert "claimed by" in str(err.value) and "ankle" in str(err.value)


def test_swap_applies_between_ticks_with_ramp(telemetry_name: str) -> None:
    loop = make_loop(["controllers.swap_ramp_s=0.01", "safety.torque_rate_limit_nm_s=1e5", "safety.restart_ramp_s=0"], telemetry_name)
    for i in range(50):
        loop.tick(i, i * loop.dt, 0.0)
    before = float(loop.rec["torque_cmd_nm"][0])
    assert abs(before) > 0.1
    assert loop.manager.request_swap("knee", "zero_torque", "tester") is None
    seen = []
    for i in range(50, 65):
        loop.tick(i, i * loop.dt, 0.0)
        seen.append(float(loop.rec["torque_cmd_nm"][0]))
    # 10 ms ramp at 1 kHz: decays over ~10 ticks, then exactly zero
    assert abs(seen[0]) > 0.5 * abs(before)
    assert all(abs(a) >= abs(b) - 1e-9 for a, b in itertools.pairwise(seen))
    assert seen[-1] == 0.0 and seen[5] != 0.0
    assert loop.manager.slots["knee"].active_name == "zero_torque"
    assert any(e["kind"] == "swap" and "joint_pd -> zero_torque" in e["detail"] for e in loop.events)
    assert "not configured" in (loop.manager.request_swap("knee", "pd_unknown", "x") or "")


def _send_estop(name: str, runtime_dir: str) -> None:
    import os

    os.environ["PROSTHESIS_RUNTIME_DIR"] = runtime_dir
    MailboxClient(name).send("estop", who="other-process", reason="test")


def test_estop_from_other_process_zeroes_torque_next_tick_and_latches(telemetry_name: str) -> None:
    import os

    loop = make_loop(["safety.estop_mode=zero_torque", "safety.torque_rate_limit_nm_s=1e5", "safety.restart_ramp_s=0"],
                     telemetry_name, telemetry=True)
    try:
        for i in range(20):
            loop.tick(i, i * loop.dt, 0.0)
        assert abs(float(loop.rec["torque_cmd_nm"][0])) > 0.1
        proc = mp.get_context("spawn").Process(target=_send_estop,
                                                args=(telemetry_name, os.environ["PROSTHESIS_RUNTIME_DIR"]))
        proc.start()
        proc.join(30)
        assert proc.exitcode == 0
        loop.tick(20, 20 * loop.dt, 0.0)
        assert loop.rec["estop"] == 1
        assert list(loop.rec["torque_cmd_nm"]) == [0.0, 0.0]
        for i in range(21, 60):
            loop.tick(i, i * loop.dt, 0.0)
            assert list(loop.rec["torque_cmd_nm"]) == [0.0, 0.0]
        MailboxClient(telemetry_name).send("reset", who="tester")
        loop.tick(60, 60 * loop.dt, 0.0)
        assert loop.rec["estop"] == 0
        reader = TelemetryReader(telemetry_name)
        events = [decode_event(e) for e in reader.events.read(0).records]
        reader.close()
        kinds = [(e["kind"], e["source"]) for e in events]
        assert ("estop", "operator:other-process") in kinds
        assert ("estop_reset", "operator:tester") in kinds
        estop_tick = next(e["tick_seq"] for e in events if e["kind"] == "estop")
        assert estop_tick == 20
    finally:
        loop.close()


def test_lockstep_run_is_deterministic(telemetry_name: str) -> None:
    results = []
    for _ in range(2):
        loop = make_loop(["duration_s=0.5"], telemetry_name)
        summary = loop.run()
        results.append((summary["ticks"], loop.rec["joint_pos_rad"].copy(), loop.rec["torque_cmd_nm"].copy()))
    assert results[0][0] == results[1][0] == 500
    np.testing.assert_array_equal(results[0][1], results[1][1])
    np.testing.assert_array_equal(results[0][2], results[1][2])


def test_realtime_scheduler_keeps_rate(telemetry_name: str) -> None:
    loop = make_loop(["scheduler.realtime=true", "scheduler.rate_hz=500", "duration_s=0.4"], telemetry_name)
    start = time.perf_counter()
    summary = loop.run()
    elapsed = time.perf_counter() - start
    assert summary["ticks"] == 200
    # paced, not free-running: 200 ticks at 500 Hz take at least 0.4 s of wall time
    assert elapsed >= 0.39
    assert summary["stages_us"]["control"]["p50"] > 0


def test_promoting_an_alternative_by_override_keeps_the_others(telemetry_name: str) -> None:
    loop = make_loop(["controllers.knee.type=zero_torque", "controllers.knee.params={}"], telemetry_name)
    slot = loop.manager.slots["knee"]
    assert slot.active_name == "zero_torque"
    assert slot.names == ["zero_torque"]  # the alternative equal to the active type is not built twice
