"""The compiled record writer gives the numpy packer's bytes, on random and edge-case ticks.

``pack_tick`` (struct-gathered scalars, one numba call) against ``pack_tick_numpy`` (numpy
assignments field by field, the packer the record was defined by): the same bytes on
seeded random snapshots with NaN (several payloads and signs), +-inf, -0.0, subnormals,
huge values (float32 overflow -> inf, as numpy's cast gives), absent parts (joints, load
cell, insole with fewer cells, IMU, truth, outputs, slots) and 0-10 devices; the compiled
path is taken for every valid tick (``fallbacks`` stays 0). Ticks the kernel refuses (an
integer that does not fit its field, a float32 array, a wrong length) go to numpy, which
decides: the same bytes, or the same exception.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import framework.loop as loop_module
import framework.telemetry.pack as pack_module
from framework.config.loader import load_config
from framework.loop import ControlLoop
from framework.services import TruthSample
from framework.signals import (
    ControllerOutput,
    DeviceHealth,
    Domain,
    EstimatedState,
    Health,
    ImuSample,
    InsoleFrame,
    JointState,
    QpStatus,
    SampleMeta,
    SensorFrame,
    Wrench,
)
from framework.telemetry.pack import SlotState, TickSnapshot, pack_tick, pack_tick_numpy
from framework.telemetry.record import TICK_DTYPE, empty_tick

ROOT = Path(__file__).resolve().parents[2]
#: float64 values the writer must keep bit for bit (two NaN payloads, a negative NaN)
SPECIAL = (math.nan, -math.nan, struct.unpack("<d", struct.pack("<Q", 0x7FF8_0000_DEAD_BEEF))[0],
           struct.unpack("<d", struct.pack("<Q", 0xFFF0_0000_0000_0001))[0],  # a signalling NaN
           math.inf, -math.inf, 0.0, -0.0, 5e-324, -2.2e-308, 1e300, -1e300, 3.4028235e38, 3.4028236e38,
           1.401298464324817e-45, 7e-46, 1.0 + 2**-30)


def value(rng: np.random.Generator) -> float:
    r = rng.random()
    if r < 0.35:
        return float(SPECIAL[rng.integers(len(SPECIAL))])
    if r < 0.5:
        return float(rng.normal() * 10.0 ** rng.integers(-40, 40))  # over float32's range both ways
    return float(rng.normal())


def array(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.array([value(rng) for _ in range(n)])


def meta(rng: np.random.Generator) -> SampleMeta:
    return SampleMeta(value(rng), value(rng), int(rng.integers(-1, 2**40)), Health(int(rng.integers(0, 3))))


def snapshot(rng: np.random.Generator) -> TickSnapshot:
    def maybe(p: float) -> bool:
        return bool(rng.random() < p)

    joints = {name: JointState(name, value(rng), value(rng), value(rng), meta(rng))
              for name in ("knee", "ankle") if maybe(0.8)}
    load_cell = Wrench(*(value(rng) for _ in range(6)), meta(rng)) if maybe(0.7) else None
    insole = (InsoleFrame(array(rng, int(rng.choice([101, 101, 60, 0, 130]))), value(rng), value(rng), value(rng),
                          value(rng), meta(rng)) if maybe(0.7) else None)
    imu = ImuSample(array(rng, 4), array(rng, 3), array(rng, 3), meta(rng)) if maybe(0.7) else None
    devices = tuple(DeviceHealth(f"d{k}", Health(int(rng.integers(0, 3))), value(rng), value(rng),
                                 int(rng.integers(0, 1000)), int(rng.integers(0, 2**32)), 0)
                    for k in range(int(rng.integers(0, 11))))
    frame = SensorFrame(value(rng), joints, load_cell, insole, imu, devices)
    state = EstimatedState(value(rng), array(rng, 5), array(rng, 5), Domain(int(rng.integers(0, 2))), value(rng),
                           array(rng, 3), array(rng, 3), maybe(0.5))
    outputs: dict[str, ControllerOutput] = {}
    for slot in ("knee", "ankle", "extra"):
        if maybe(0.6):
            torques = {j: value(rng) for j in ("knee", "ankle") if maybe(0.6)}
            desired = {j: value(rng) for j in ("knee", "ankle") if maybe(0.6)}
            desired_vel = {j: value(rng) for j in desired if maybe(0.7)}
            outputs[slot] = ControllerOutput(
                torques, value(rng), value(rng), value(rng), value(rng), QpStatus(int(rng.integers(0, 4))),
                int(rng.integers(0, 2**32)), value(rng), desired, desired_vel,
                contact_domain=int(rng.integers(-1, 4)))
    slots = [SlotState(int(j), int(rng.integers(0, 256)), maybe(0.3)) for j in (0, 1) if maybe(0.8)]
    if maybe(0.2):
        slots.reverse()
    truth = (TruthSample(value(rng), array(rng, 5), array(rng, 5), array(rng, 3), array(rng, 3), value(rng))
             if maybe(0.6) else None)
    stages = tuple(value(rng) for _ in range(6))
    return TickSnapshot(
        int(rng.integers(0, 2**62)), value(rng), int(rng.integers(-2**62, 2**62)), frame, state, outputs,
        {j: value(rng) for j in ("knee", "ankle") if maybe(0.8)}, {j: value(rng) for j in ("knee", "ankle") if maybe(0.8)},
        slots, int(rng.integers(0, 2**32)), maybe(0.2), maybe(0.5), value(rng), int(rng.integers(0, 2**32)),
        int(rng.integers(0, 2**32)), stages, truth)  # type: ignore[arg-type]


def both(tick: TickSnapshot, blank: np.ndarray | None = None) -> tuple[bytes, bytes, int]:
    """(compiled bytes, numpy bytes, fallbacks taken by the compiled one)."""
    blank = empty_tick() if blank is None else blank
    fast, ref = empty_tick(), empty_tick()
    fast[...] = np.frombuffer(np.random.default_rng(1).bytes(TICK_DTYPE.itemsize), dtype=TICK_DTYPE)[0]  # garbage
    before = pack_module._views(fast, blank).fallbacks
    with np.errstate(all="ignore"):  # numpy warns on a float32 overflow or a signalling NaN; the kernel does not
        pack_tick(fast, blank, tick)
        pack_tick_numpy(ref, blank, tick)
    return fast.tobytes(), ref.tobytes(), pack_module._views(fast, blank).fallbacks - before


def test_the_compiled_writer_is_there() -> None:
    assert pack_module._kernel is not None
    rec = empty_tick()
    assert pack_module._views(rec, empty_tick()).compiled is not None


def test_random_and_edge_case_ticks_pack_to_the_same_bytes() -> None:
    rng = np.random.default_rng(20261216)
    differing = []
    state_only = 0  # ticks for the kernel entry without sensor and truth arrays
    for i in range(600):
        tick = snapshot(rng)
        fast, ref, fallbacks = both(tick)
        assert fallbacks == 0, f"tick {i} went to numpy"
        if fast != ref:
            differing.append(i)
        state_only += tick.frame.insole is None and tick.frame.imu is None and tick.truth is None
    assert differing == []
    assert 10 <= state_only <= 590  # both kernel entries were taken


def test_float32_overflow_is_inf_and_nan_bits_are_kept() -> None:
    tick = snapshot(np.random.default_rng(3))
    tick.stage_us = (1e300, -1e300, 3.4028236e38, math.nan, -0.0, 7e-46)
    tick.lateness_us = 1e39
    tick.t_s = SPECIAL[2]  # a NaN with a payload, float64 field
    fast, ref, fallbacks = both(tick)
    assert fallbacks == 0 and fast == ref
    rec = np.frombuffer(fast, dtype=TICK_DTYPE)[0]
    stage = rec["stage_us"]
    assert stage[0] == np.inf and stage[1] == -np.inf and stage[2] == np.inf and rec["lateness_us"] == np.inf
    assert np.isnan(stage[3]) and math.copysign(1.0, float(stage[4])) == -1.0 and stage[5] == 0.0
    assert struct.pack("<d", float(rec["t_s"])) == struct.pack("<d", SPECIAL[2])


@pytest.mark.parametrize("change", ["seq_negative", "u1_overflow", "slot_index", "device_lost", "float32_q",
                                    "short_q", "list_q", "float_seq", "numpy_int"])
def test_what_the_kernel_refuses_numpy_decides(change: str) -> None:
    """The same bytes, or the same exception, as numpy alone; the tick went to numpy."""
    rng = np.random.default_rng(7)
    tick = snapshot(rng)
    while not tick.frame.devices or not tick.outputs:
        tick = snapshot(rng)
    if change == "seq_negative":
        tick.seq = -1
    elif change == "u1_overflow":
        tick.estop = 256  # type: ignore[assignment]
    elif change == "slot_index":
        tick.slots = [SlotState(-1, 3, True)]  # numpy: the last joint
    elif change == "device_lost":
        device = tick.frame.devices[0]
        devices = (DeviceHealth(device.name, device.health, 1.0, 0.0, 1, 2**32, 0), *tick.frame.devices[1:])
        tick.frame = SensorFrame(tick.frame.t_s, tick.frame.joints, None, None, None, devices)
    elif change in ("float32_q", "short_q", "list_q"):
        with np.errstate(all="ignore"):
            q32 = tick.state.q.astype(np.float32)
        q: Any = {"float32_q": q32, "short_q": np.ones(1),
                  "list_q": [1.0, 2.0, 3.0, 4.0, 5.0]}[change]
        s = tick.state
        tick.state = EstimatedState(s.t_s, q, s.qd, s.domain, s.phase, s.socket_wrench, s.ground, s.in_contact)
    elif change == "float_seq":
        tick.seq = 12.0  # type: ignore[assignment]
    elif change == "numpy_int":
        tick.overruns = np.int64(2**33)  # type: ignore[assignment]  # numpy's cast wraps it
    blank = empty_tick()
    fast, ref = empty_tick(), empty_tick()
    views = pack_module._views(fast, blank)
    before = views.fallbacks
    errors = []
    for fn, rec in ((pack_tick, fast), (pack_tick_numpy, ref)):
        try:
            with np.errstate(all="ignore"):
                fn(rec, blank, tick)
            errors.append(None)
        except Exception as exc:  # compared below
            errors.append(type(exc))
    assert errors[0] == errors[1]
    if errors[0] is None:
        assert fast.tobytes() == ref.tobytes()
    if change == "short_q":  # a (1,) array broadcasts in numpy: a valid record
        assert errors[0] is None and (ref["q"] == 1.0).all()
    if change in ("seq_negative", "u1_overflow", "device_lost"):
        assert errors[0] is OverflowError
    assert views.fallbacks == before + 1


def test_a_changed_byte_is_seen() -> None:
    """The comparison can fail: the writer's output differs from a record with one field changed."""
    tick = snapshot(np.random.default_rng(11))
    fast, ref, _ = both(tick)
    assert fast == ref
    tick.steps += 1
    changed, _, _ = both(tick)
    assert changed != ref


@pytest.mark.parametrize("config", ["sim_rubber_floor.yaml", "bench_stand.yaml"])
def test_a_trial_packs_every_tick_compiled(config: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every tick of a short lockstep trial takes the compiled path and equals numpy's record."""
    cfg = load_config(ROOT / "configs" / config, ["duration_s=0.3", "scheduler.rate_hz=1000",
                                                  "scheduler.realtime=false"])
    loop = ControlLoop.from_config(cfg, telemetry=False)
    loop.use_record_buffer(False)  # the bench stand would pack through the record buffer: this tests pack_tick
    ref = empty_tick()
    mismatched = []
    original = pack_module.pack_tick

    def check(rec: np.ndarray, blank: np.ndarray, tick: TickSnapshot) -> None:
        original(rec, blank, tick)
        pack_tick_numpy(ref, blank, tick)
        if rec.tobytes() != ref.tobytes():
            mismatched.append(tick.seq)

    monkeypatch.setattr(loop_module, "pack_tick", check)
    loop.services.start()
    loop.hal.start()
    try:
        i = 0
        while loop.tick(i, i * loop.dt, 0.0):
            i += 1
    finally:
        loop.hal.stop()
        loop.services.stop()
    assert loop.seq == 300
    assert mismatched == []
    assert pack_module._views(loop.rec, loop.blank).fallbacks == 0


def test_the_writer_is_chosen_per_record_and_both_give_the_same_bytes() -> None:
    tick = snapshot(np.random.default_rng(5))
    blank, rec, ref = empty_tick(), empty_tick(), empty_tick()
    pack_tick_numpy(ref, blank, tick)
    views = pack_module._views(rec, blank)
    for on in (False, True, False):
        assert pack_module.use_compiled_writer(rec, blank, on) is on
        assert (views.compiled is not None) is on
        before = views.fallbacks
        pack_tick(rec, blank, tick)
        assert rec.tobytes() == ref.tobytes() and views.fallbacks == before


@pytest.mark.parametrize("realtime", [True, False])
def test_a_paced_loop_packs_with_numpy_an_unpaced_one_compiled(realtime: bool) -> None:
    cfg = load_config(ROOT / "configs" / "bench_stand.yaml", [f"scheduler.realtime={str(realtime).lower()}"])
    loop = ControlLoop.from_config(cfg, telemetry=False)
    try:
        assert (pack_module._views(loop.rec, loop.blank).compiled is None) is realtime
    finally:
        loop.close()
