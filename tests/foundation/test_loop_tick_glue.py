"""The loop's cheaper per-tick glue ("Loop, third step") gives the same records and keeps
the per-tick objects immutable.

- A 2 s lockstep bench-stand run (joint PDs, 1 kHz) packs records whose digest (timing
  fields zeroed) is the one main at 3a023ff gives: the same bits, tick by tick.
- ``JointPD.update`` against the previous code (verbatim below) on seeded random states:
  torques, set-points and their rates equal as bits.
- Every object a controller gets in a tick (``ControlInputs``, the estimate, the sensor
  frame, its joint samples, metas and device healths) refuses assignment.
- ``_slot_states`` keeps its list until a slot changes, and a swap and a fallback edge show
  in the next record.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from framework.config.loader import load_config
from framework.controller import ControlInputs
from framework.loop import ControlLoop
from framework.signals import Domain, EstimatedState, SensorFrame
from plugins.basic import JointPD, JointPDConfig

ROOT = Path(__file__).resolve().parents[2]
#: sha256 of the 2000 records of the run below on main 3a023ff (wall_ns, stage_us, lateness_us zeroed)
MAIN_DIGEST = "42e9773ee92d50e8ee9e121362367467abad9dac1e2cd573f2687caf695d0b7d"


def stand_loop(duration_s: float) -> ControlLoop:
    cfg = load_config(ROOT / "configs" / "bench_stand.yaml", [f"duration_s={duration_s}", "scheduler.rate_hz=1000",
                                                               "scheduler.realtime=false"])
    return ControlLoop.from_config(cfg, telemetry=False)


def run(loop: ControlLoop, each: Any = None) -> int:
    loop.services.start()
    loop.hal.start()
    try:
        i = 0
        while True:
            if each is not None:
                each(i, loop)
            if not loop.tick(i, i * loop.dt, 0.0):
                break
            i += 1
    finally:
        loop.hal.stop()
        loop.services.stop()
    return i + 1


def test_bench_stand_records_are_mains() -> None:
    """Through the record buffer (the stand's default) and through pack_tick."""
    for buffered in (True, False):
        loop = stand_loop(2.0)
        assert loop.use_record_buffer(buffered) is buffered
        digest = hashlib.sha256()
        torques: list[float] = []

        def keep(i: int, lp: ControlLoop, digest: Any = digest, torques: list[float] = torques) -> None:
            if i > 0:  # the record of tick i - 1
                copy = lp.rec.copy()
                copy["wall_ns"], copy["stage_us"], copy["lateness_us"] = 0, 0, 0
                digest.update(copy.tobytes())
                torques.append(float(lp.rec["torque_cmd_nm"][0]))

        ticks = run(loop, keep)
        keep(ticks, loop)
        assert ticks == 2000
        assert len(torques) == 2000 and max(abs(t) for t in torques) > 1.0  # the PDs did work
        assert digest.hexdigest() == MAIN_DIGEST


class PreviousJointPD(JointPD):
    """``JointPD.update`` as it was before this step (verbatim)."""

    def update(self, inputs: ControlInputs) -> Any:
        from framework.signals import ControllerOutput

        p = self.config
        q = float(inputs.state.q[self.index])
        qd = float(inputs.state.qd[self.index])
        omega = 2.0 * math.pi * p.frequency_hz
        target = self.target + p.amplitude_rad * math.sin(omega * inputs.t_s)
        target_vel = p.amplitude_rad * omega * math.cos(omega * inputs.t_s)
        tau = p.kp_nm_rad * (target - q) + p.kd_nm_s_rad * (target_vel - qd)
        return ControllerOutput({self.joint: tau}, desired_rad={self.joint: target},
                                desired_vel_rad_s={self.joint: target_vel})


def bits(x: float) -> bytes:
    return struct.pack("<d", x)


@pytest.mark.parametrize("joint", ["knee", "ankle"])
def test_joint_pd_gives_the_previous_bits(joint: str) -> None:
    rng = np.random.default_rng(13)
    checked = 0
    for _ in range(40):
        params = {"joint": joint, "kp_nm_rad": float(rng.uniform(0, 2000)), "kd_nm_s_rad": float(rng.uniform(0, 100)),
                  "setpoint_rad": float(rng.normal()) if rng.random() < 0.7 else None,
                  "amplitude_rad": float(rng.uniform(0, 1)) if rng.random() < 0.7 else 0.0,
                  "frequency_hz": float(rng.uniform(0.01, 10))}
        config = JointPDConfig.model_validate(params)
        new, old = JointPD(config, "knee"), PreviousJointPD(config, "knee")
        start = EstimatedState(0.0, rng.normal(size=5), rng.normal(size=5), Domain.STANCE, 0.0, np.zeros(3),
                               np.zeros(3), False)
        new.activate(start)
        old.activate(start)
        for _ in range(50):
            t = float(rng.uniform(-10, 1000))
            q, qd = rng.normal(size=5) * 10.0 ** rng.integers(-3, 3), rng.normal(size=5)
            if rng.random() < 0.1:
                q[3:] = [-0.0, math.inf][int(rng.integers(2))]
            state = EstimatedState(t, q, qd, Domain.NON_STANCE, 0.0, np.zeros(3), np.zeros(3), False)
            inputs = ControlInputs(t, 0.001, state, SensorFrame(t, {}, None, None, None), {})
            a, b = new.update(inputs), old.update(inputs)
            assert list(a.torque_nm) == list(b.torque_nm) == [joint]
            assert bits(a.torque_nm[joint]) == bits(b.torque_nm[joint]) or (
                math.isnan(a.torque_nm[joint]) and math.isnan(b.torque_nm[joint]))
            assert bits(a.desired_rad[joint]) == bits(b.desired_rad[joint])
            assert bits(a.desired_vel_rad_s[joint]) == bits(b.desired_vel_rad_s[joint])
            checked += 1
    assert checked == 2000


def test_what_a_controller_gets_refuses_assignment(monkeypatch: pytest.MonkeyPatch) -> None:
    """A plugin that assigns a field of its inputs (or of what they hold) gets an error."""
    seen: list[ControlInputs] = []
    original = JointPD.update

    def spy(self: JointPD, inputs: ControlInputs) -> Any:
        seen.append(inputs)
        return original(self, inputs)

    monkeypatch.setattr(JointPD, "update", spy)
    loop = stand_loop(0.01)
    assert run(loop) == 10
    assert len(seen) == 20  # two slots, ten ticks
    inputs = seen[-1]
    frame = inputs.sensors
    targets: list[tuple[Any, str, Any]] = [
        (inputs, "t_s", 1.0), (inputs, "known_torques_nm", {}), (inputs, "state", None),
        (inputs.state, "q", np.zeros(5)), (inputs.state, "valid", False), (frame, "joints", {}),
        (frame.joints["knee"], "position_rad", 0.0), (frame.joints["knee"].meta, "seq", 0),
        (frame.devices[0], "age_s", 0.0),
    ]
    for obj, name, value in targets:
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(obj, name, value)
        with pytest.raises((dataclasses.FrozenInstanceError, AttributeError, TypeError)):
            obj.__dict__  # noqa: B018 - slotted: no instance dict to write into
    # the slew reference is a read-only view
    with pytest.raises(TypeError):
        inputs.applied_nm["knee"] = 0.0  # type: ignore[index]
    # and the values are this tick's: the knee's sample is the one the record holds
    assert frame.joints["knee"].position_rad == float(loop.rec["joint_pos_rad"][0])


def test_slot_states_follow_a_swap_and_a_fallback() -> None:
    loop = stand_loop(0.05)
    states: list[list[Any]] = []
    records: list[tuple[int, int]] = []

    def each(i: int, lp: ControlLoop) -> None:
        if i == 10:
            assert lp.manager.request_swap("knee", "zero_torque", "test") is None
        if i == 30:  # the knee slot's zero_torque fails from here on: its fallback runs
            def broken(inputs: ControlInputs) -> Any:
                raise RuntimeError("broken on purpose")

            lp.manager.slots["knee"].active.update = broken  # type: ignore[method-assign]
        if i > 0:
            states.append(lp._slot_cache)
            records.append((int(lp.rec["active_controller"][0]), int(lp.rec["fallback_active"][0])))

    assert run(loop, each) == 50
    assert records[0] == (0, 0) and records[8] == (0, 0)
    assert records[10] == (1, 0)  # tick 10 swapped to zero_torque (index 1 of joint_pd, zero_torque)
    assert records[30] == (1, 1)  # tick 30 on the knee's fallback
    # the list is rebuilt only on the two edges
    assert len({id(s) for s in states}) == 3
    assert states[5] is states[9] and states[11] is states[29] and states[31] is states[-1]


def test_stand_joint_clips_as_min_max_did() -> None:
    """StandJoint.command_torque's comparisons against max(-limit, min(limit, torque)),
    bits included (NaN gives +limit, -0.0 stays -0.0)."""
    from framework.config.loader import load_config as load
    from hal.standin import BenchStand, StandJoint

    device = load(ROOT / "configs" / "bench_stand.yaml").device
    rng = np.random.default_rng(5)
    values = [math.nan, -math.nan, math.inf, -math.inf, 0.0, -0.0, 5e-324, -5e-324, 1e300, -1e300,
              *rng.normal(0.0, 60.0, 2000).tolist()]
    checked = 0
    for limit in (0.0, -0.0, 1e-300, 30.0, 60.0, math.inf):
        joint = StandJoint("knee", BenchStand(device), limit)
        joint.enable()
        for x in values:
            joint.command_torque(x, 0.0)
            assert bits(joint.pendulum.torque) == bits(max(-limit, min(limit, x)))
            checked += 1
        joint.disable()
        joint.command_torque(1.0, 0.0)
        assert bits(joint.pendulum.torque) == bits(0.0)
    assert checked == 6 * 2010


def test_a_slot_change_is_counted_by_value() -> None:
    """The record's slot states are rebuilt when SlotRuntime.changes moves: every change of
    active_name or fallback_active counts, wherever it is made; same-value writes do not."""
    from framework.manager import SlotRuntime

    loop = stand_loop(0.01)
    slot = loop.manager.slots["knee"]
    first = loop._slot_states()
    assert loop._slot_states() is first
    before = SlotRuntime.changes
    slot.fallback_active = False  # the same value
    slot.standing_by = True  # not recorded
    assert SlotRuntime.changes == before and loop._slot_states() is first
    slot.fallback_active = True
    assert SlotRuntime.changes == before + 1
    second = loop._slot_states()
    assert second is not first and second[0].fallback_active is True
    slot.active_name = "zero_torque"
    third = loop._slot_states()
    assert SlotRuntime.changes == before + 2 and third[0].active_index == 1
