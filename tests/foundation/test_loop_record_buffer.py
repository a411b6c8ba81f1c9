"""The tick record buffer (docs/architecture.md, "The tick record buffer") writes the bytes
``pack_tick`` writes.

- Seeded random joints-only ticks (NaN payloads, -0.0, +-inf, subnormals, float32 overflow;
  0-10 devices; random outputs, torques, slots and counters), stored as the loop stores
  them (the layer's frame values, the joint-only estimator's, the loop's own) and
  committed, against :func:`pack_tick_numpy` on the same tick's snapshot: the same bytes
  whenever the buffer commits, and the buffer commits every tick ``struct`` can pack.
- A bench-stand run with a swap, a fallback, an e-stop and a trial: every record through
  the buffer equals the record of the same run packed by ``pack_tick`` (timing fields
  zeroed), and the buffer was used on every tick.
- Who opts in: a joints-only layer and the joint-only estimator; a layer with a load cell
  or a subclass that reads its own way is not bound, and the loop then packs as before.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import framework.loop as loop_module
import framework.telemetry.pack as pack_module
from framework.config.loader import load_config
from framework.loop import ControlLoop, JointOnlyEstimator
from framework.manager import TickDecision
from framework.signals import (
    ControllerOutput,
    DeviceHealth,
    EstimatedState,
    Health,
    JointState,
    QpStatus,
    SensorFrame,
)
from framework.telemetry.pack import RecordBuffer, SlotState, TickSnapshot, pack_tick_numpy
from framework.telemetry.record import empty_tick
from hal.interfaces import HardwareLayer, _store_frame
from tests.foundation.test_pack_compiled import meta, value

ROOT = Path(__file__).resolve().parents[2]


def stand_loop(duration_s: float, config: str = "bench_stand.yaml") -> ControlLoop:
    cfg = load_config(ROOT / "configs" / config, [f"duration_s={duration_s}", "scheduler.rate_hz=1000",
                                                 "scheduler.realtime=false"])
    return ControlLoop.from_config(cfg, telemetry=False)


class Steps:
    steps = 0


def test_the_record_indices_are_the_records_fields() -> None:
    """The literal indices hal/interfaces.py and loop.py store at are pack.py's R_* (checked
    against TICK_DTYPE at import: the layout exists)."""
    assert pack_module._BUFFER_LAYOUT is not None
    p = pack_module
    assert (p.R_JOINT_POS, p.R_JOINT_VEL, p.R_JOINT_TORQUE) == (17, 19, 21)
    assert (p.R_SENSOR_SEQ, p.R_SENSOR_T, p.R_SENSOR_HEALTH) == (62, 66, 70)
    assert (p.R_DEVICE_HEALTH, p.R_DEVICE_AGE, p.R_DEVICE_LOST) == (80, 88, 96)
    assert (p.R_Q, p.R_QD, p.R_DOMAIN, p.R_EST_GROUND, p.R_SOCKET, p.R_CONTACT) == (3, 8, 13, 74, 77, 16)
    assert (p.R_DESIRED, p.R_DESIRED_VEL, p.R_CTRL, p.R_CMD, p.R_CLF_V, p.R_QP_STATUS) == (23, 25, 27, 29, 31, 35)
    assert (p.R_ACTIVE, p.R_FALLBACK, p.R_STAGE, p.R_STEPS) == (38, 40, 104, 115)


def test_random_joint_only_ticks_commit_numpys_bytes(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(20261217)
    loop = stand_loop(0.01)
    monkeypatch.setattr(time, "time_ns", lambda: 1_700_000_000_123_456_789)
    rec, ref, blank = empty_tick(), empty_tick(), empty_tick()
    buffer = RecordBuffer(rec, blank)
    estimator = JointOnlyEstimator()
    assert estimator.bind_record(buffer.values)
    committed = differing = 0
    for i in range(800):
        t = value(rng)
        joints = {name: JointState(name, value(rng), value(rng), value(rng), meta(rng))
                  for name in ("ankle", "knee", "hip") if rng.random() < 0.7}  # any order, a joint the record lacks
        devices = tuple(DeviceHealth(f"d{k}", Health(int(rng.integers(0, 3))), 1.0,
                                     value(rng) if rng.random() < 0.8 else float(rng.random()),
                                     int(rng.integers(0, 1000)), int(rng.integers(0, 2**32)), 0)
                        for k in range(int(rng.integers(0, 11))))
        frame = SensorFrame(t, joints, None, None, None, devices)
        outputs: dict[str, ControllerOutput] = {}
        for slot in ("knee", "ankle", "extra"):
            if rng.random() < 0.6:
                torques = {j: value(rng) for j in ("knee", "ankle") if rng.random() < 0.6}
                desired = {j: value(rng) for j in ("knee", "ankle") if rng.random() < 0.6}
                outputs[slot] = ControllerOutput(
                    torques, value(rng), value(rng), value(rng), value(rng), QpStatus(int(rng.integers(0, 4))),
                    int(rng.integers(0, 2**32)), float(rng.random()), desired,
                    {j: value(rng) for j in desired if rng.random() < 0.7}, contact_domain=int(rng.integers(-1, 4)))
        ctrl = {j: value(rng) for j in ("knee", "ankle") if rng.random() < 0.8}
        cmd = {j: value(rng) for j in ("knee", "ankle") if rng.random() < 0.8}
        slots = [SlotState(j, int(rng.integers(0, 256)), bool(rng.random() < 0.3)) for j in (0, 1)
                 if rng.random() < 0.8]
        flags, estop, trial = int(rng.integers(0, 2**16)), bool(rng.random() < 0.2), bool(rng.random() < 0.5)
        lateness = float(rng.random()) if rng.random() < 0.9 else value(rng)
        stages = tuple(float(rng.random() * 100) if rng.random() < 0.95 else value(rng) for _ in range(6))
        loop.seq, loop.trial_active, loop.safety.estopped = int(rng.integers(0, 2**62)), trial, estop
        loop.stats.overruns = int(rng.integers(0, 2**32))
        walking: Any = Steps()
        walking.steps = int(rng.integers(0, 2**32))
        loop.walking = walking
        monkeypatch.setattr(loop, "_slot_states", lambda slots=slots: slots)
        # as a tick stores them: read, estimate, then the loop's own values at publish
        buffer.begin()
        _store_frame(buffer.values, frame)
        state = estimator.update(frame)
        decision = TickDecision(ctrl, outputs)
        stored = loop._store_tick(buffer.values, t, decision, cmd, flags, lateness, stages)
        assert stored
        with np.errstate(all="ignore"):
            pack_tick_numpy(ref, blank, TickSnapshot(
                loop.seq, t, time.time_ns(), frame, state, outputs, ctrl, cmd, slots, flags, estop, trial, lateness,
                loop.stats.overruns, loop.walking.steps, stages, None))  # type: ignore[arg-type]
        if buffer.commit():
            committed += 1
            differing += rec.tobytes() != ref.tobytes()
        else:  # only a float32 overflow (struct's "f") may refuse here: device ages, stages, lateness
            f4 = [d.age_s * 1e3 for d in devices[:8]] + list(stages) + [lateness] + [
                o.solve_time_s * 1e6 for o in outputs.values()]
            with np.errstate(all="ignore"):
                assert any(math.isfinite(x) and np.isinf(np.float32(x)) for x in f4), f"tick {i} refused"
    assert differing == 0
    assert committed >= 300  # the comparison ran on most ticks


def run(loop: ControlLoop, each: Any = None) -> list[bytes]:
    records = []
    loop.services.start()
    loop.hal.start()
    try:
        i = 0
        while True:
            if each is not None:
                each(i, loop)
            go = loop.tick(i, i * loop.dt, 0.0)
            rec = loop.rec.copy()
            rec["wall_ns"], rec["stage_us"], rec["lateness_us"] = 0, 0, 0
            records.append(rec.tobytes())
            i += 1
            if not go:
                break
    finally:
        loop.hal.stop()
        loop.services.stop()
    return records


def events(i: int, loop: ControlLoop) -> None:
    if i == 100:
        assert loop.manager.request_swap("knee", "zero_torque", "test") is None
    if i == 200:
        def broken(inputs: Any) -> Any:
            raise RuntimeError("broken on purpose")

        loop.manager.slots["knee"].active.update = broken  # type: ignore[method-assign]
    if i == 300:
        loop.safety.estop(i * loop.dt, "test", "test")
    if i == 350:
        loop.trial_active = True
    if i == 400:
        loop.safety.reset(i * loop.dt, "test")


def test_a_bench_stand_run_through_the_buffer_is_pack_ticks(monkeypatch: pytest.MonkeyPatch) -> None:
    packed: list[int] = []
    original = loop_module.pack_tick

    def counting(rec: np.ndarray, blank: np.ndarray, tick: TickSnapshot) -> None:
        packed.append(tick.seq)
        original(rec, blank, tick)

    monkeypatch.setattr(loop_module, "pack_tick", counting)
    fast = stand_loop(0.5)
    assert fast._record is not None
    fast_records = run(fast, events)
    assert packed == []  # every tick went through the buffer
    classic = stand_loop(0.5)
    assert classic.use_record_buffer(False) is False
    classic_records = run(classic, events)
    assert len(packed) == 500
    assert len(fast_records) == len(classic_records) == 500
    assert [i for i, (a, b) in enumerate(zip(fast_records, classic_records, strict=True)) if a != b] == []
    # the run did go through its edges: zero_torque, its fallback, the e-stop, the trial
    rec = np.frombuffer(fast_records[-1], dtype=fast.rec.dtype)[0]
    assert int(rec["active_controller"][0]) == 1 and int(rec["fallback_active"][0]) == 1
    assert int(rec["trial_active"]) == 1
    flags = {int(np.frombuffer(r, dtype=fast.rec.dtype)[0]["safety_flags"]) for r in fast_records}
    assert len(flags) >= 3


def test_who_takes_the_buffer() -> None:
    values: list[Any] = [0] * 133
    loop = stand_loop(0.01)
    assert loop._record is not None and loop.hal._record is loop._record.values
    assert loop.use_record_buffer(False) is False and loop.hal._record is None
    assert loop.use_record_buffer(True) is True

    class OwnRead(HardwareLayer):
        def read(self, now_s: float) -> SensorFrame:
            return super().read(now_s)

    assert OwnRead(joints={}).bind_record(values) is False
    layer = HardwareLayer(joints={}, load_cell=loop.hal.joints["knee"])  # any device: only its presence counts
    assert layer.bind_record(values) is False and layer._record is None
    assert HardwareLayer(joints={}).bind_record(values) is True

    class OwnEstimate(JointOnlyEstimator):  # would leave the estimate's record values blank
        def update(self, frame: SensorFrame) -> EstimatedState:
            return super().update(frame)

    assert OwnEstimate().bind_record(values) is False and JointOnlyEstimator().bind_record(values) is True
    # a sim trial (load cell, insole, IMU, truth) packs as before
    sim = stand_loop(0.01, "sim_rubber_floor.yaml")
    try:
        assert sim._record is None
    finally:
        sim.services.stop()
