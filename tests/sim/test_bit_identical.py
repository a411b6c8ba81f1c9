"""The fast paths of issue 13 give the same bits as the straightforward code they replace.

One 2 s lockstep trial of ``configs/sim_rubber_floor.yaml`` at 1 kHz (force-sensing
ID-CLF-QP, 2 kHz plant, telemetry off). Every tick is checked against a reference computed
here, in the test, the plain way:

- the record :func:`framework.telemetry.pack.pack_tick` wrote (byte copy of the blank,
  cached field views) against a field-by-field packing of the same tick snapshot
  (``ref[...] = blank``, then ``ref[name] = value``), compared as bytes, NaNs included;
- the world's history walk (:meth:`SimWorld._row_at`, over a Python mirror of the row
  times) against a full scan of the history's time column for the newest row at or before
  each sensor's sample instant;
- and the whole tick stream of a second run with the same seed, byte for byte.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import framework.loop as loop_module
import framework.telemetry.pack as pack_module
from framework.config.loader import load_config
from framework.loop import ControlLoop
from framework.signals import JOINT_NAMES, QpStatus
from framework.telemetry.pack import TickSnapshot
from framework.telemetry.record import MAX_DEVICES, N_INSOLE_CELLS, empty_tick
from hal.sim.world import _T, SimWorld

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sim_rubber_floor.yaml"
DURATION_S = 2.0
#: sample delays (s) the history walk is checked at, besides the configured sensors'
DELAYS_S = (0.0, 0.0005, 0.001, 0.0023, 0.01, 0.1)


def reference_pack(blank: np.ndarray, tick: TickSnapshot) -> np.ndarray:
    """The tick record packed field by field, the obvious way."""
    rec = np.empty((), dtype=blank.dtype)
    rec[...] = blank
    state, frame = tick.state, tick.frame
    for name, value in (("seq", tick.seq), ("t_s", tick.t_s), ("wall_ns", tick.wall_ns), ("q", state.q),
                        ("qd", state.qd), ("domain", int(state.domain)), ("phase", state.phase),
                        ("in_contact", state.in_contact), ("est_ground", state.ground),
                        ("socket_wrench", state.socket_wrench)):
        rec[name] = value
    for i, joint in enumerate(JOINT_NAMES):
        js = frame.joints.get(joint)
        if js is not None:
            rec["joint_pos_rad"][i] = js.position_rad
            rec["joint_vel_rad_s"][i] = js.velocity_rad_s
            rec["joint_torque_meas_nm"][i] = js.torque_nm
        rec["torque_ctrl_nm"][i] = tick.ctrl_torques_nm.get(joint, 0.0)
        rec["torque_cmd_nm"][i] = tick.cmd_torques_nm.get(joint, 0.0)
    knee = None
    for output in tick.outputs.values():
        for i, joint in enumerate(JOINT_NAMES):
            if joint in output.desired_rad:
                rec["desired_rad"][i] = output.desired_rad[joint]
                rec["desired_vel_rad_s"][i] = output.desired_vel_rad_s.get(joint, math.nan)
        if "knee" in output.torque_nm:
            knee = output
    if knee is None:
        rec["qp_status"] = int(QpStatus.NOT_APPLICABLE)
    else:
        rec["clf_v"], rec["clf_vdot"], rec["clf_bound"] = knee.clf_v, knee.clf_vdot, knee.clf_bound
        rec["delta"], rec["qp_status"] = knee.delta, int(knee.qp_status)
        rec["qp_iterations"], rec["solve_us"] = knee.qp_iterations, knee.solve_time_s * 1e6
    for slot in tick.slots:
        rec["active_controller"][slot.joint_index] = slot.active_index
        rec["fallback_active"][slot.joint_index] = slot.fallback_active
    metas: list[Any] = [next(iter(frame.joints.values())).meta if frame.joints else None, None, None, None]
    if frame.load_cell is not None:
        rec["load_cell"] = frame.load_cell.as_array()
        metas[1] = frame.load_cell.meta
    if frame.insole is not None:
        ins = frame.insole
        n = min(N_INSOLE_CELLS, ins.cells_kpa.shape[0])
        rec["insole_cells_kpa"][:n] = ins.cells_kpa[:n]
        rec["insole_fz_n"], rec["insole_my_nm"] = ins.fz_n, ins.my_nm
        rec["insole_cop_m"] = (ins.cop_x_m, ins.cop_y_m)
        metas[2] = ins.meta
    if frame.imu is not None:
        rec["imu_quat_wxyz"], rec["imu_gyro_rad_s"] = frame.imu.quat_wxyz, frame.imu.gyro_rad_s
        rec["imu_accel_m_s2"] = frame.imu.accel_m_s2
        metas[3] = frame.imu.meta
    for i, meta in enumerate(metas):
        if meta is not None:
            rec["sensor_seq"][i], rec["sensor_t_sample_s"][i] = meta.seq, meta.t_sample_s
            rec["sensor_health"][i] = int(meta.health)
    for i, health in enumerate(frame.devices[:MAX_DEVICES]):
        rec["device_health"][i] = int(health.health)
        rec["device_age_ms"][i] = health.age_s * 1e3
        rec["device_lost"][i] = health.lost
    for name, value in (("lateness_us", tick.lateness_us), ("overruns", tick.overruns),
                        ("safety_flags", tick.safety_flags), ("estop", tick.estop),
                        ("trial_active", tick.trial_active), ("steps", tick.steps), ("stage_us", tick.stage_us)):
        rec[name] = value
    if tick.truth is not None:
        truth = tick.truth
        rec["true_q"], rec["true_qd"] = truth.q, truth.qd
        rec["true_ground"], rec["true_socket_wrench"] = truth.ground_wrench, truth.socket_wrench
        rec["true_cop_x_m"] = truth.cop_x_m
    return rec


def scanned_row(world: SimWorld, t: float) -> np.ndarray:
    """Newest history row at or before ``t`` by a full scan (the oldest kept if none is)."""
    times = world.history[:, _T]
    kept = np.isfinite(times)
    at_or_before = kept & (times <= t + 1e-12)
    if not at_or_before.any():
        return world.history[np.where(kept, times, np.inf).argmin()]
    return world.history[np.where(at_or_before, times, -np.inf).argmax()]


TIMING_FIELDS = ("wall_ns", "lateness_us", "stage_us", "solve_us")


def run(monkeypatch: pytest.MonkeyPatch | None = None) -> dict[str, Any]:
    config = load_config(CONFIG, [f"duration_s={DURATION_S}", "scheduler.rate_hz=1000",
                                  "scheduler.realtime=false"])
    loop = ControlLoop.from_config(config, telemetry=False)
    world = loop.services.get("sim").world  # type: ignore[union-attr]
    checks = {"packs": 0, "pack_mismatch": [], "walks": 0, "walk_mismatch": []}
    if monkeypatch is not None:
        fast_pack = loop_module.pack_tick

        def pack_and_check(rec: np.ndarray, blank: np.ndarray, tick: TickSnapshot) -> None:
            fast_pack(rec, blank, tick)
            checks["packs"] += 1
            checks["last_snapshot"] = (blank, tick)
            if rec.tobytes() != reference_pack(blank, tick).tobytes():
                checks["pack_mismatch"].append(tick.seq)

        monkeypatch.setattr(loop_module, "pack_tick", pack_and_check)
    sensors = config.sim.sensors
    delays = (*DELAYS_S, sensors.encoder.delay_s, sensors.encoder.delay_s + sensors.encoder.velocity_window_s,
              sensors.load_cell.delay_s)
    ticks = []
    loop.services.start()
    loop.hal.start()
    try:
        i = 0
        while True:
            keep = loop.tick(i, i * loop.dt, 0.0)
            ticks.append(loop.rec.copy())
            if monkeypatch is not None:
                for delay in delays:
                    t = world.t - delay
                    checks["walks"] += 1
                    if world._row_at(t).tobytes() != scanned_row(world, t).tobytes():
                        checks["walk_mismatch"].append((i, delay))
            i += 1
            if not keep:
                break
    finally:
        loop.hal.stop()
        loop.services.stop()
    records = np.array(ticks)
    for name in TIMING_FIELDS:
        records[name] = 0
    checks["records"] = records
    return checks


@pytest.fixture(scope="module")
def checked() -> Any:
    with pytest.MonkeyPatch.context() as mp:
        yield run(mp)


def test_tick_records_equal_field_by_field_packing(checked: dict[str, Any]) -> None:
    assert checked["packs"] == int(DURATION_S * 1000)
    assert checked["pack_mismatch"] == []


def test_history_walk_finds_the_scanned_row(checked: dict[str, Any]) -> None:
    assert checked["walks"] == int(DURATION_S * 1000) * (len(DELAYS_S) + 3)
    assert checked["walk_mismatch"] == []


def test_same_seed_gives_the_same_bits(checked: dict[str, Any]) -> None:
    again = run()["records"]
    first = checked["records"]
    assert first.shape == again.shape == (int(DURATION_S * 1000),)
    assert first.tobytes() == again.tobytes()
    # and the trial did something: the knee moved and the QP solved
    assert np.ptp(first["joint_pos_rad"][:, 0]) > 0.2
    assert (first["qp_status"] == int(QpStatus.SOLVED)).mean() > 0.5


def test_packing_into_many_records_and_blanks(checked: dict[str, Any]) -> None:
    """More records than the view cache holds, and a new blank for a cached record: each
    packing still equals the reference, and the cache stays bounded."""
    blank, tick = checked["last_snapshot"]
    want = reference_pack(blank, tick).tobytes()
    records = [empty_tick() for _ in range(3 * pack_module._MAX_VIEWS)]
    for rec in records + records[:3]:
        pack_module.pack_tick(rec, blank, tick)
        assert rec.tobytes() == want
    assert len(pack_module._VIEWS) <= pack_module._MAX_VIEWS
    other = empty_tick()
    other["device_health"][MAX_DEVICES - 1] = 3  # an unused slot: only the blank sets it
    pack_module.pack_tick(records[0], other, tick)
    assert records[0].tobytes() == reference_pack(other, tick).tobytes()
    assert records[0]["device_health"][MAX_DEVICES - 1] == 3
    with pytest.raises(ValueError, match="0-d records"):
        pack_module.pack_tick(np.zeros(2, dtype=blank.dtype), blank, tick)


def test_reference_pack_sees_a_changed_field() -> None:
    """The byte comparison can fail: one flipped field is a different record."""
    a, b = empty_tick(), empty_tick()
    assert a.tobytes() == b.tobytes()
    b["insole_cells_kpa"][100] = 1.0
    assert a.tobytes() != b.tobytes()
