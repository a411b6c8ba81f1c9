"""Packing one tick into its telemetry record: a pure function of the tick.

:func:`pack_tick` starts every tick from the blank template
(:func:`framework.telemetry.record.empty_tick`), so a joint or sensor that is
absent this tick is NaN (or -1 / 255 for sequence numbers and device slots),
never the previous tick's value.
"""

from __future__ import annotations

import math
import operator
import struct
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from framework.services import TruthSample
from framework.signals import (
    JOINT_NAMES,
    ControllerOutput,
    DeviceHealth,
    EstimatedState,
    QpStatus,
    SampleMeta,
    SensorFrame,
)
from framework.telemetry.record import MAX_DEVICES, N_INSOLE_CELLS, TICK_DTYPE

try:  # numba is a dependency; without it (or if its cache is unusable) numpy packs
    from framework.telemetry import _pack_kernel

    _kernel: Any = _pack_kernel
except Exception:  # any import failure means: no compiled writer
    _kernel = None


@dataclass(slots=True)
class SlotState:
    """Which controller of a joint's slot ran this tick."""

    joint_index: int
    active_index: int
    fallback_active: bool


@dataclass(slots=True)
class TickSnapshot:
    """Everything one tick produced that goes into its record."""

    seq: int
    t_s: float
    wall_ns: int
    frame: SensorFrame
    state: EstimatedState
    outputs: dict[str, ControllerOutput]
    ctrl_torques_nm: dict[str, float]
    cmd_torques_nm: dict[str, float]
    slots: list[SlotState]
    safety_flags: int
    estop: bool
    trial_active: bool
    lateness_us: float
    overruns: int
    steps: int
    #: read, estimate, control, safety, write of this tick; publish of the previous tick
    stage_us: tuple[float, float, float, float, float, float]
    truth: TruthSample | None


class _Views:
    """A view per field of one record (and byte views of it and its blank), made once.

    Indexing a structured record by field name builds a new view on every access (about
    0.2 us each, 60-odd per tick), and ``rec[...] = blank`` copies field by field (about
    30 us); a byte copy into a cached view does the same in under 1 us. The dtype is packed
    (no padding), so the bytes are exactly the fields.
    """

    def __init__(self, rec: np.ndarray, blank: np.ndarray) -> None:
        self.rec = rec
        self.blank = blank
        self.rec_bytes = rec.reshape(1).view(np.uint8)
        self.blank_bytes = blank.reshape(1).view(np.uint8)
        self.fields: dict[str, np.ndarray] = {name: rec[name] for name in rec.dtype.names or ()}
        #: the compiled writer's scratch, for the record layout it was built for
        self.compiled = _Scratch() if rec.dtype == TICK_DTYPE and _kernel is not None else None
        #: ticks the compiled writer handed to numpy (a test expects none in a trial)
        self.fallbacks = 0


#: views per record, keyed by the record's id (the entry holds the record, so the id
#: cannot be reused while cached); a loop packs into one record for its whole life
_VIEWS: dict[int, _Views] = {}
_MAX_VIEWS = 16
_VIEWS_LOCK = threading.Lock()  # only taken on a miss: two threads packing may both add


def _views(rec: np.ndarray, blank: np.ndarray) -> _Views:
    views = _VIEWS.get(id(rec))
    if views is None or views.rec is not rec or views.blank is not blank:
        if rec.shape != () or rec.dtype != blank.dtype or blank.shape != ():
            raise ValueError(f"pack_tick needs two 0-d records of one dtype, got {rec.shape} {rec.dtype} "
                             f"and {blank.shape} {blank.dtype}")
        views = _Views(rec, blank)
        with _VIEWS_LOCK:
            while len(_VIEWS) >= _MAX_VIEWS:
                del _VIEWS[next(iter(_VIEWS))]
            _VIEWS[id(rec)] = views
    return views


def use_compiled_writer(rec: np.ndarray, blank: np.ndarray, on: bool) -> bool:
    """Choose the writer for ``rec`` (packed from ``blank``): the compiled one (the default
    where numba is there) or numpy's. Returns whether the compiled one is now used.

    The loop turns it off when it is paced in real time: on this shared machine each period
    starts with cold caches, and cold the compiled path (numba's dispatch ~4.5 us, the
    struct and the gathering) measured 2-5 us slower than numpy's element writes, while
    unpaced (lockstep, warm) it is the faster one (docs/decisions/performance.md, "Loop,
    second step"). The choice lives in the record's cached views: should more than
    ``_MAX_VIEWS`` records be packed in turn, an evicted record returns to the default.
    """
    views = _views(rec, blank)
    if not on:
        views.compiled = None
    elif views.compiled is None and rec.dtype == TICK_DTYPE and _kernel is not None:
        views.compiled = _Scratch()
    return views.compiled is not None


def pack_tick(rec: np.ndarray, blank: np.ndarray, tick: TickSnapshot) -> None:
    """Write ``tick`` into ``rec`` (a 0-d ``TICK_DTYPE`` array), starting from ``blank``.

    The compiled writer when the tick is what it expects (numbers of the fields' kinds,
    float64 arrays of the fields' lengths); anything else is packed by
    :func:`pack_tick_numpy`, whose result is the definition (same bytes, same errors).
    """
    views = _views(rec, blank)
    if views.compiled is not None:
        try:
            if _pack_compiled(views, views.compiled, tick):
                return
        except Exception:  # whatever it was, the numpy path decides (and raises if it must)
            pass
        views.fallbacks += 1
    _pack_numpy(views, tick)


def pack_tick_numpy(rec: np.ndarray, blank: np.ndarray, tick: TickSnapshot) -> None:
    """The same record by numpy assignments, field by field: the reference of the compiled
    writer and its fallback."""
    _pack_numpy(_views(rec, blank), tick)


def _pack_numpy(views: _Views, tick: TickSnapshot) -> None:
    views.rec_bytes[...] = views.blank_bytes
    f = views.fields
    f["seq"][...] = tick.seq
    f["t_s"][...] = tick.t_s
    f["wall_ns"][...] = tick.wall_ns
    state = tick.state
    f["q"][...] = state.q
    f["qd"][...] = state.qd
    f["domain"][...] = int(state.domain)
    f["phase"][...] = state.phase
    f["in_contact"][...] = state.in_contact
    f["est_ground"][...] = state.ground
    f["socket_wrench"][...] = state.socket_wrench
    _pack_joints(f, tick)
    _pack_controllers(f, tick.outputs)
    active, fallback = f["active_controller"], f["fallback_active"]
    for slot in tick.slots:
        active[slot.joint_index] = slot.active_index
        fallback[slot.joint_index] = slot.fallback_active
    _pack_sensors(f, tick.frame)
    _pack_devices(f, tick.frame.devices)
    f["lateness_us"][...] = tick.lateness_us
    f["overruns"][...] = tick.overruns
    f["safety_flags"][...] = tick.safety_flags
    f["estop"][...] = tick.estop
    f["trial_active"][...] = tick.trial_active
    f["steps"][...] = tick.steps
    f["stage_us"][...] = tick.stage_us
    if tick.truth is not None:
        truth = tick.truth
        f["true_q"][...] = truth.q
        f["true_qd"][...] = truth.qd
        f["true_ground"][...] = truth.ground_wrench
        f["true_socket_wrench"][...] = truth.socket_wrench
        f["true_cop_x_m"][...] = truth.cop_x_m


def _pack_joints(f: dict[str, np.ndarray], tick: TickSnapshot) -> None:
    joints = tick.frame.joints
    pos, vel, meas = f["joint_pos_rad"], f["joint_vel_rad_s"], f["joint_torque_meas_nm"]
    ctrl, cmd = f["torque_ctrl_nm"], f["torque_cmd_nm"]
    for i, joint in enumerate(JOINT_NAMES):
        js = joints.get(joint)
        if js is not None:
            pos[i] = js.position_rad
            vel[i] = js.velocity_rad_s
            meas[i] = js.torque_nm
        ctrl[i] = tick.ctrl_torques_nm.get(joint, 0.0)
        cmd[i] = tick.cmd_torques_nm.get(joint, 0.0)


def _pack_controllers(f: dict[str, np.ndarray], outputs: dict[str, ControllerOutput]) -> None:
    knee_output = None
    desired, desired_vel = f["desired_rad"], f["desired_vel_rad_s"]
    for output in outputs.values():
        for i, joint in enumerate(JOINT_NAMES):
            if joint in output.desired_rad:
                desired[i] = output.desired_rad[joint]
                desired_vel[i] = output.desired_vel_rad_s.get(joint, math.nan)
        if "knee" in output.torque_nm:
            knee_output = output
        if output.contact_domain >= 0:
            f["contact_domain"][...] = output.contact_domain
    if knee_output is None:
        f["qp_status"][...] = int(QpStatus.NOT_APPLICABLE)
        return
    f["clf_v"][...] = knee_output.clf_v
    f["clf_vdot"][...] = knee_output.clf_vdot
    f["clf_bound"][...] = knee_output.clf_bound
    f["delta"][...] = knee_output.delta
    f["qp_status"][...] = int(knee_output.qp_status)
    f["qp_iterations"][...] = knee_output.qp_iterations
    f["solve_us"][...] = knee_output.solve_time_s * 1e6


def _pack_sensors(f: dict[str, np.ndarray], frame: SensorFrame) -> None:
    metas: list[SampleMeta | None] = [None, None, None, None]
    if frame.joints:
        metas[0] = next(iter(frame.joints.values())).meta
    if frame.load_cell is not None:
        lc = frame.load_cell
        # the six floats as Wrench.as_array() orders them, without building the array
        f["load_cell"][...] = (lc.fx_n, lc.fy_n, lc.fz_n, lc.mx_nm, lc.my_nm, lc.mz_nm)
        metas[1] = lc.meta
    if frame.insole is not None:
        ins = frame.insole
        n = min(N_INSOLE_CELLS, ins.cells_kpa.shape[0])
        f["insole_cells_kpa"][:n] = ins.cells_kpa[:n]
        f["insole_fz_n"][...] = ins.fz_n
        f["insole_my_nm"][...] = ins.my_nm
        f["insole_cop_m"][...] = (ins.cop_x_m, ins.cop_y_m)
        metas[2] = ins.meta
    if frame.imu is not None:
        f["imu_quat_wxyz"][...] = frame.imu.quat_wxyz
        f["imu_gyro_rad_s"][...] = frame.imu.gyro_rad_s
        f["imu_accel_m_s2"][...] = frame.imu.accel_m_s2
        metas[3] = frame.imu.meta
    seq, t_sample, health = f["sensor_seq"], f["sensor_t_sample_s"], f["sensor_health"]
    for i, meta in enumerate(metas):
        if meta is not None:
            seq[i] = meta.seq
            t_sample[i] = meta.t_sample_s
            health[i] = int(meta.health)


def _pack_devices(f: dict[str, np.ndarray], devices: tuple[DeviceHealth, ...]) -> None:
    health, age, lost = f["device_health"], f["device_age_ms"], f["device_lost"]
    for i, device in enumerate(devices[:MAX_DEVICES]):
        health[i] = int(device.health)
        age[i] = device.age_s * 1e3
        lost[i] = device.lost


# ---- the compiled writer's layout --------------------------------------------------------
# The scalars of a tick in two runs (doubles, then int64s), in the order _pack_compiled
# gathers them, each with its field, element, and the presence bit that says whether it is
# written (0: always). Bits: 1/2 knee/ankle joint sample, 3/4 knee/ankle desired, 5 a knee
# output, 6 a contact domain, 7/8 knee/ankle slot, 9 load cell, 10 insole, 11 IMU,
# 12-15 the four inputs' sample metas, 16-23 device slots, 24 truth.
_P_JOINT, _P_DESIRED, _P_KNEE_OUT, _P_CONTACT, _P_SLOT = 1, 3, 5, 6, 7
_P_LOAD_CELL, _P_INSOLE, _P_IMU, _P_META, _P_DEVICE, _P_TRUTH = 9, 10, 11, 12, 16, 24
if JOINT_NAMES != ("knee", "ankle") or MAX_DEVICES != 8:  # the bits above assume these: numpy packs
    _kernel = None

_FLOATS: list[tuple[str, int, int]] = [
    ("t_s", 0, 0), ("phase", 0, 0),
    *[(name, j, _P_JOINT + j) for j in range(2)
      for name in ("joint_pos_rad", "joint_vel_rad_s", "joint_torque_meas_nm")],
    ("torque_ctrl_nm", 0, 0), ("torque_ctrl_nm", 1, 0), ("torque_cmd_nm", 0, 0), ("torque_cmd_nm", 1, 0),
    ("desired_rad", 0, _P_DESIRED), ("desired_rad", 1, _P_DESIRED + 1),
    ("desired_vel_rad_s", 0, _P_DESIRED), ("desired_vel_rad_s", 1, _P_DESIRED + 1),
    ("clf_v", 0, _P_KNEE_OUT), ("clf_vdot", 0, _P_KNEE_OUT), ("clf_bound", 0, _P_KNEE_OUT),
    ("delta", 0, _P_KNEE_OUT), ("solve_us", 0, _P_KNEE_OUT),
    *[("load_cell", k, _P_LOAD_CELL) for k in range(6)],
    ("insole_fz_n", 0, _P_INSOLE), ("insole_my_nm", 0, _P_INSOLE),
    ("insole_cop_m", 0, _P_INSOLE), ("insole_cop_m", 1, _P_INSOLE),
    *[("sensor_t_sample_s", k, _P_META + k) for k in range(4)],
    *[("device_age_ms", k, _P_DEVICE + k) for k in range(MAX_DEVICES)],
    *[("stage_us", k, 0) for k in range(6)],
    ("lateness_us", 0, 0), ("true_cop_x_m", 0, _P_TRUTH),
]
_INTS: list[tuple[str, int, int]] = [
    ("seq", 0, 0), ("wall_ns", 0, 0), ("domain", 0, 0), ("in_contact", 0, 0),
    ("contact_domain", 0, _P_CONTACT), ("qp_status", 0, 0), ("qp_iterations", 0, _P_KNEE_OUT),
    ("active_controller", 0, _P_SLOT), ("active_controller", 1, _P_SLOT + 1),
    ("fallback_active", 0, _P_SLOT), ("fallback_active", 1, _P_SLOT + 1),
    *[("sensor_seq", k, _P_META + k) for k in range(4)],
    *[("sensor_health", k, _P_META + k) for k in range(4)],
    *[("device_health", k, _P_DEVICE + k) for k in range(MAX_DEVICES)],
    *[("device_lost", k, _P_DEVICE + k) for k in range(MAX_DEVICES)],
    ("overruns", 0, 0), ("safety_flags", 0, 0), ("estop", 0, 0), ("trial_active", 0, 0), ("steps", 0, 0),
]
#: the arrays, in the kernel's argument order: field, presence bit
_ARRAYS: list[tuple[str, int]] = [
    ("q", 0), ("qd", 0), ("est_ground", 0), ("socket_wrench", 0), ("insole_cells_kpa", _P_INSOLE),
    ("imu_quat_wxyz", _P_IMU), ("imu_gyro_rad_s", _P_IMU), ("imu_accel_m_s2", _P_IMU),
    ("true_q", _P_TRUTH), ("true_qd", _P_TRUTH), ("true_ground", _P_TRUTH), ("true_socket_wrench", _P_TRUTH),
]
_KINDS = {"<f8": 0, "<f4": 1, "|u1": 2, "<u4": 3, "<i8": 4, "<u8": 5}


def _layout() -> np.ndarray:
    """The kernel's table: one row per scalar, then one per array (see ``_pack_kernel``)."""
    rows = []
    for run, entries in ((0, _FLOATS), (1, _INTS)):
        for source, (name, element, bit) in enumerate(entries):
            sub, offset = TICK_DTYPE.fields[name][:2]  # type: ignore[index]
            kind = _KINDS[sub.base.str]
            if (kind <= 1) != (run == 0):
                raise TypeError(f"tick field {name} ({sub.base.str}) is not in the right scalar run")
            rows.append((kind, offset + element * sub.base.itemsize, source, bit, 1))
    for source, (name, bit) in enumerate(_ARRAYS):
        sub, offset = TICK_DTYPE.fields[name][:2]  # type: ignore[index]
        kind = _KINDS[sub.base.str]
        if kind > 1 or len(sub.shape) != 1:
            raise TypeError(f"tick field {name} ({sub}) is not a float array")
        rows.append((6 + kind, offset, source, bit, sub.shape[0]))
    return np.array(rows, dtype=np.int64)


_TABLE = _layout()
_N_FLOATS = len(_FLOATS)
_STRUCT = struct.Struct(f"<{len(_FLOATS)}d{len(_INTS)}q")
_NONE = np.zeros(0)  # the argument of an absent array (its presence bit is clear: never read)
_NAN = math.nan
_NOT_APPLICABLE = int(QpStatus.NOT_APPLICABLE)
_HEALTH, _LOST = operator.attrgetter("health"), operator.attrgetter("lost")
_DEVICE_BITS = [((1 << n) - 1) << _P_DEVICE for n in range(MAX_DEVICES + 1)]
_PAD = [[0] * (MAX_DEVICES - n) for n in range(MAX_DEVICES + 1)]  # never mutated (+ builds a new list)


class _Scratch:
    """The gathered scalars' bytes (``buffer``, and ``view`` of it for ``struct``)."""

    __slots__ = ("buffer", "view")

    def __init__(self) -> None:
        self.buffer = np.zeros(_STRUCT.size, dtype=np.uint8)
        self.view = memoryview(self.buffer)  # type: ignore[arg-type]  # numpy arrays are buffers


def _pack_compiled(views: _Views, scratch: _Scratch, tick: TickSnapshot) -> bool:
    """Gather the tick's scalars (the same choices the numpy path makes) and write the
    record in one compiled call. False: the kernel refused a value (numpy packs)."""
    frame = tick.frame
    state = tick.state
    present = 1
    joints = frame.joints
    knee = joints.get("knee")
    ankle = joints.get("ankle")
    if knee is not None:
        present |= 1 << _P_JOINT
        kp, kv, kt = knee.position_rad, knee.velocity_rad_s, knee.torque_nm
    else:
        kp = kv = kt = 0.0
    if ankle is not None:
        present |= 2 << _P_JOINT
        ap, av, at = ankle.position_rad, ankle.velocity_rad_s, ankle.torque_nm
    else:
        ap = av = at = 0.0
    ctrl, cmd = tick.ctrl_torques_nm, tick.cmd_torques_nm
    # the controllers: a later output's desired values and contact domain win, as in numpy's
    dk = da = dvk = dva = 0.0
    knee_output = None
    contact = 0
    for output in tick.outputs.values():
        desired = output.desired_rad
        if desired:
            if "knee" in desired:
                dk, dvk = desired["knee"], output.desired_vel_rad_s.get("knee", _NAN)
                present |= 1 << _P_DESIRED
            if "ankle" in desired:
                da, dva = desired["ankle"], output.desired_vel_rad_s.get("ankle", _NAN)
                present |= 2 << _P_DESIRED
        if "knee" in output.torque_nm:
            knee_output = output
        if output.contact_domain >= 0:
            contact = output.contact_domain
            present |= 1 << _P_CONTACT
    if knee_output is not None:
        present |= 1 << _P_KNEE_OUT
        clf_v, clf_vdot, clf_bound, delta = (knee_output.clf_v, knee_output.clf_vdot, knee_output.clf_bound,
                                             knee_output.delta)
        solve_us = knee_output.solve_time_s * 1e6
        qp_status, qp_iterations = int(knee_output.qp_status), knee_output.qp_iterations
    else:
        clf_v = clf_vdot = clf_bound = delta = solve_us = 0.0
        qp_status, qp_iterations = _NOT_APPLICABLE, 0
    ak = aa = fk = fa = 0
    for slot in tick.slots:
        index = slot.joint_index
        if index == 0:
            ak, fk = slot.active_index, slot.fallback_active
            present |= 1 << _P_SLOT
        elif index == 1:
            aa, fa = slot.active_index, slot.fallback_active
            present |= 2 << _P_SLOT
        else:
            return False  # numpy's indexing decides (a negative index is a valid one there)
    # the sensors
    m0 = next(iter(joints.values())).meta if joints else None
    lc = frame.load_cell
    if lc is not None:
        present |= 1 << _P_LOAD_CELL
        lc0, lc1, lc2, lc3, lc4, lc5 = lc.fx_n, lc.fy_n, lc.fz_n, lc.mx_nm, lc.my_nm, lc.mz_nm
        m1 = lc.meta
    else:
        lc0 = lc1 = lc2 = lc3 = lc4 = lc5 = 0.0
        m1 = None
    ins = frame.insole
    if ins is not None:
        present |= 1 << _P_INSOLE
        cells = ins.cells_kpa
        ifz, imy, icx, icy = ins.fz_n, ins.my_nm, ins.cop_x_m, ins.cop_y_m
        m2 = ins.meta
    else:
        cells = _NONE
        ifz = imy = icx = icy = 0.0
        m2 = None
    imu = frame.imu
    if imu is not None:
        present |= 1 << _P_IMU
        quat, gyro, accel = imu.quat_wxyz, imu.gyro_rad_s, imu.accel_m_s2
        m3 = imu.meta
    else:
        quat = gyro = accel = _NONE
        m3 = None
    # unrolled: four metas; Health is an IntEnum, which struct packs as its int
    h0: int
    h1: int
    h2: int
    h3: int
    if m0 is not None:
        present |= 1 << _P_META
        t0, s0, h0 = m0.t_sample_s, m0.seq, m0.health
    else:
        t0, s0, h0 = 0.0, 0, 0
    if m1 is not None:
        present |= 2 << _P_META
        t1, s1, h1 = m1.t_sample_s, m1.seq, m1.health
    else:
        t1, s1, h1 = 0.0, 0, 0
    if m2 is not None:
        present |= 4 << _P_META
        t2, s2, h2 = m2.t_sample_s, m2.seq, m2.health
    else:
        t2, s2, h2 = 0.0, 0, 0
    if m3 is not None:
        present |= 8 << _P_META
        t3, s3, h3 = m3.t_sample_s, m3.seq, m3.health
    else:
        t3, s3, h3 = 0.0, 0, 0
    devices = frame.devices
    n = len(devices)
    if n > MAX_DEVICES:
        devices, n = devices[:MAX_DEVICES], MAX_DEVICES
    present |= _DEVICE_BITS[n]
    pad = _PAD[n]
    ages = [d.age_s * 1e3 for d in devices]  # the multiply stays in Python: its type rules, not the kernel's
    truth = tick.truth
    if truth is not None:
        present |= 1 << _P_TRUTH
        tq, tqd, tg, ts, tcop = truth.q, truth.qd, truth.ground_wrench, truth.socket_wrench, truth.cop_x_m
    else:
        tq = tqd = tg = ts = _NONE
        tcop = 0.0
    buffer = scratch.buffer
    _STRUCT.pack_into(
        scratch.view, 0,
        tick.t_s, state.phase, kp, kv, kt, ap, av, at,
        ctrl.get("knee", 0.0), ctrl.get("ankle", 0.0), cmd.get("knee", 0.0), cmd.get("ankle", 0.0),
        dk, da, dvk, dva, clf_v, clf_vdot, clf_bound, delta, solve_us,
        lc0, lc1, lc2, lc3, lc4, lc5, ifz, imy, icx, icy, t0, t1, t2, t3, *ages, *pad, *tick.stage_us, tick.lateness_us, tcop,
        tick.seq, tick.wall_ns, int(state.domain), int(state.in_contact), contact, qp_status, qp_iterations,
        ak, aa, fk, fa, s0, s1, s2, s3, h0, h1, h2, h3, *map(_HEALTH, devices), *pad, *map(_LOST, devices), *pad,
        tick.overruns, tick.safety_flags, tick.estop, tick.trial_active, tick.steps)
    if ins is None and imu is None and truth is None:  # the array arguments not needed: not passed
        return bool(_kernel.pack_record_state_only(
            views.rec_bytes, views.blank_bytes, buffer, _N_FLOATS, _TABLE, present,
            state.q, state.qd, state.ground, state.socket_wrench) == 0)
    return bool(_kernel.pack_record(
        views.rec_bytes, views.blank_bytes, buffer, _N_FLOATS, _TABLE, present,
        state.q, state.qd, state.ground, state.socket_wrench, cells, quat, gyro, accel, tq, tqd, tg, ts) == 0)


# ---- the record buffer: values written where they are produced (opt-in) ---------------
# docs/architecture.md, "The tick record buffer". The record's scalars (all but the insole's
# 101 cells) as one Python list in TICK_DTYPE order; producers that opt in store their
# values at these indices as they make them, the loop stores its own, and one ``struct``
# call packs the list. Index of each field's first scalar:
R_SEQ, R_T, R_WALL, R_Q, R_QD, R_DOMAIN, R_PHASE, R_IN_CONTACT, R_CONTACT = 0, 1, 2, 3, 8, 13, 14, 15, 16
R_JOINT_POS, R_JOINT_VEL, R_JOINT_TORQUE, R_DESIRED, R_DESIRED_VEL = 17, 19, 21, 23, 25
R_CTRL, R_CMD, R_CLF_V, R_CLF_VDOT, R_CLF_BOUND, R_DELTA = 27, 29, 31, 32, 33, 34
R_QP_STATUS, R_QP_ITERATIONS, R_SOLVE_US, R_ACTIVE, R_FALLBACK = 35, 36, 37, 38, 40
R_INSOLE_FZ, R_INSOLE_MY, R_INSOLE_COP, R_LOAD_CELL = 42, 43, 44, 46
R_IMU_QUAT, R_IMU_GYRO, R_IMU_ACCEL = 52, 56, 59
R_SENSOR_SEQ, R_SENSOR_T, R_SENSOR_HEALTH, R_EST_GROUND, R_SOCKET = 62, 66, 70, 74, 77
R_DEVICE_HEALTH, R_DEVICE_AGE, R_DEVICE_LOST, R_STAGE = 80, 88, 96, 104
R_LATENESS, R_OVERRUNS, R_FLAGS, R_ESTOP, R_TRIAL, R_STEPS = 110, 111, 112, 113, 114, 115
R_TRUE_Q, R_TRUE_QD, R_TRUE_GROUND, R_TRUE_SOCKET, R_TRUE_COP = 116, 121, 126, 129, 132
_R_HEAD, _R_COUNT = 42, 133  # scalars before the insole cells; all of them
_CODES = {"<f8": "d", "<f4": "f", "|u1": "B", "<u4": "I", "<i8": "q", "<u8": "Q"}


def _buffer_layout() -> tuple[struct.Struct, int, int] | None:
    """(struct of the 133 scalars as one run, the cells' byte offset, the cells' bytes), or
    None when TICK_DTYPE is not the layout the indices above were written for."""
    expected = {"seq": R_SEQ, "t_s": R_T, "wall_ns": R_WALL, "q": R_Q, "qd": R_QD, "domain": R_DOMAIN,
                "phase": R_PHASE, "in_contact": R_IN_CONTACT, "contact_domain": R_CONTACT,
                "joint_pos_rad": R_JOINT_POS, "joint_vel_rad_s": R_JOINT_VEL, "joint_torque_meas_nm": R_JOINT_TORQUE,
                "desired_rad": R_DESIRED, "desired_vel_rad_s": R_DESIRED_VEL, "torque_ctrl_nm": R_CTRL,
                "torque_cmd_nm": R_CMD, "clf_v": R_CLF_V, "clf_vdot": R_CLF_VDOT, "clf_bound": R_CLF_BOUND,
                "delta": R_DELTA, "qp_status": R_QP_STATUS, "qp_iterations": R_QP_ITERATIONS, "solve_us": R_SOLVE_US,
                "active_controller": R_ACTIVE, "fallback_active": R_FALLBACK, "insole_fz_n": R_INSOLE_FZ,
                "insole_my_nm": R_INSOLE_MY, "insole_cop_m": R_INSOLE_COP, "load_cell": R_LOAD_CELL,
                "imu_quat_wxyz": R_IMU_QUAT, "imu_gyro_rad_s": R_IMU_GYRO, "imu_accel_m_s2": R_IMU_ACCEL,
                "sensor_seq": R_SENSOR_SEQ, "sensor_t_sample_s": R_SENSOR_T, "sensor_health": R_SENSOR_HEALTH,
                "est_ground": R_EST_GROUND, "socket_wrench": R_SOCKET, "device_health": R_DEVICE_HEALTH,
                "device_age_ms": R_DEVICE_AGE, "device_lost": R_DEVICE_LOST, "stage_us": R_STAGE,
                "lateness_us": R_LATENESS, "overruns": R_OVERRUNS, "safety_flags": R_FLAGS, "estop": R_ESTOP,
                "trial_active": R_TRIAL, "steps": R_STEPS, "true_q": R_TRUE_Q, "true_qd": R_TRUE_QD,
                "true_ground": R_TRUE_GROUND, "true_socket_wrench": R_TRUE_SOCKET, "true_cop_x_m": R_TRUE_COP}
    names = [n for n in TICK_DTYPE.names or () if n != "insole_cells_kpa"]
    head_fields = 25  # seq ... fallback_active, then the insole's cells
    if names != list(expected) or (TICK_DTYPE.names or ())[head_fields] != "insole_cells_kpa":
        return None
    fmt, n, head_bytes = "<", 0, 0
    for k, name in enumerate(names):
        sub = TICK_DTYPE.fields[name][0]  # type: ignore[index]
        if expected[name] != n or sub.base.str not in _CODES or len(sub.shape) > 1:
            return None
        count = sub.shape[0] if sub.shape else 1
        fmt += f"{count}{_CODES[sub.base.str]}"
        n += count
        head_bytes += sub.itemsize if k < head_fields else 0
    cells, cells_at = TICK_DTYPE.fields["insole_cells_kpa"][:2]  # type: ignore[index]
    run = struct.Struct(fmt)
    if n != _R_COUNT or head_bytes != cells_at or run.size + cells.itemsize != TICK_DTYPE.itemsize:
        return None
    return run, cells_at, cells.itemsize


_BUFFER_LAYOUT = _buffer_layout() if JOINT_NAMES == ("knee", "ankle") and MAX_DEVICES == 8 else None


class RecordBuffer:
    """One record's scalars as a list (``values``, indices ``R_*``), packed into the record.

    Per tick: :meth:`begin` resets ``values`` to the blank's (what is absent stays the
    blank's NaN / -1 / 255), the producers and the loop store their values, :meth:`commit`
    writes the record: the 133 scalars with one ``struct`` call into a scratch run, copied
    around the insole's cells, which keep the blank's bytes (a tick with an insole is packed
    by :func:`pack_tick`). Conversions are the compiled writer's (``d`` is the double as it
    is; ``f`` the double -> float cast, ``cvtsd2ss``); what ``struct`` refuses (an integer
    out of its field's range, a float where an integer goes, a float32 overflow) makes
    :meth:`commit` return False and the caller packs the tick with :func:`pack_tick`, which
    decides as always.
    """

    __slots__ = ("_blank_bytes", "_blank_cells", "_blank_seen", "_blank_values", "_cells", "_head", "_rec_view",
                 "_run", "_scratch", "_scratch_view", "blank_reads", "values")

    def __init__(self, rec: np.ndarray, blank: np.ndarray) -> None:
        if _BUFFER_LAYOUT is None or rec.dtype != TICK_DTYPE:
            raise ValueError("the record buffer needs a TICK_DTYPE record of the layout it was written for")
        views = _views(rec, blank)
        self._run, cells_at, cells_len = _BUFFER_LAYOUT
        self._head = cells_at
        self._cells = slice(cells_at, cells_at + cells_len)
        self._rec_view = memoryview(views.rec_bytes)  # type: ignore[arg-type]  # numpy arrays are buffers
        self._blank_bytes = views.blank_bytes
        self._blank_seen = b""
        self._blank_values: list[Any] = []
        self._blank_cells = b""
        self._scratch = bytearray(self._run.size)
        self._scratch_view = memoryview(self._scratch)
        self.values: list[Any] = [0] * _R_COUNT
        #: how many times the blank's values were read (a value cached from them is stale
        #: when this changed)
        self.blank_reads = 0

    def begin(self) -> list[Any]:
        """The tick's list, reset to the blank's values (the blank is read again when its
        bytes changed: a 1.6 kB copy and compare, ~0.2 us)."""
        now = self._blank_bytes.tobytes()
        if now != self._blank_seen:
            cells = self._cells
            self._blank_values = list(self._run.unpack(now[: cells.start] + now[cells.stop:]))
            self._blank_cells = now[cells]
            self._blank_seen = now
            self.blank_reads += 1
        values = self.values
        values[:] = self._blank_values
        return values

    def commit(self) -> bool:
        """Write the record from ``values``; False: ``struct`` refused a value (nothing is
        left half-written that the caller's :func:`pack_tick` does not overwrite)."""
        try:
            self._run.pack_into(self._scratch, 0, *self.values)
        except (struct.error, OverflowError, TypeError, ValueError):
            return False
        rec, scratch, head, cells = self._rec_view, self._scratch_view, self._head, self._cells
        rec[:head] = scratch[:head]
        rec[cells] = self._blank_cells
        rec[cells.stop:] = scratch[head:]
        return True
