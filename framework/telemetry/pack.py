"""Packing one tick into its telemetry record: a pure function of the tick.

:func:`pack_tick` starts every tick from the blank template
(:func:`framework.telemetry.record.empty_tick`), so a joint or sensor that is
absent this tick is NaN (or -1 / 255 for sequence numbers and device slots),
never the previous tick's value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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
from framework.telemetry.record import MAX_DEVICES, N_INSOLE_CELLS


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


def pack_tick(rec: np.ndarray, blank: np.ndarray, tick: TickSnapshot) -> None:
    """Write ``tick`` into ``rec`` (a 0-d ``TICK_DTYPE`` array), starting from ``blank``."""
    rec[...] = blank
    rec["seq"] = tick.seq
    rec["t_s"] = tick.t_s
    rec["wall_ns"] = tick.wall_ns
    state = tick.state
    rec["q"] = state.q
    rec["qd"] = state.qd
    rec["domain"] = int(state.domain)
    rec["phase"] = state.phase
    rec["in_contact"] = state.in_contact
    rec["est_ground"] = state.ground
    rec["socket_wrench"] = state.socket_wrench
    _pack_joints(rec, tick)
    _pack_controllers(rec, tick.outputs)
    for slot in tick.slots:
        rec["active_controller"][slot.joint_index] = slot.active_index
        rec["fallback_active"][slot.joint_index] = slot.fallback_active
    _pack_sensors(rec, tick.frame)
    _pack_devices(rec, tick.frame.devices)
    rec["lateness_us"] = tick.lateness_us
    rec["overruns"] = tick.overruns
    rec["safety_flags"] = tick.safety_flags
    rec["estop"] = tick.estop
    rec["trial_active"] = tick.trial_active
    rec["steps"] = tick.steps
    rec["stage_us"] = tick.stage_us
    if tick.truth is not None:
        truth = tick.truth
        rec["true_q"] = truth.q
        rec["true_qd"] = truth.qd
        rec["true_ground"] = truth.ground_wrench
        rec["true_socket_wrench"] = truth.socket_wrench
        rec["true_cop_x_m"] = truth.cop_x_m


def _pack_joints(rec: np.ndarray, tick: TickSnapshot) -> None:
    joints = tick.frame.joints
    for i, joint in enumerate(JOINT_NAMES):
        js = joints.get(joint)
        if js is not None:
            rec["joint_pos_rad"][i] = js.position_rad
            rec["joint_vel_rad_s"][i] = js.velocity_rad_s
            rec["joint_torque_meas_nm"][i] = js.torque_nm
        rec["torque_ctrl_nm"][i] = tick.ctrl_torques_nm.get(joint, 0.0)
        rec["torque_cmd_nm"][i] = tick.cmd_torques_nm.get(joint, 0.0)


def _pack_controllers(rec: np.ndarray, outputs: dict[str, ControllerOutput]) -> None:
    knee_output = None
    for output in outputs.values():
        for i, joint in enumerate(JOINT_NAMES):
            if joint in output.desired_rad:
                rec["desired_rad"][i] = output.desired_rad[joint]
                rec["desired_vel_rad_s"][i] = output.desired_vel_rad_s.get(joint, math.nan)
        if "knee" in output.torque_nm:
            knee_output = output
    if knee_output is None:
        rec["qp_status"] = int(QpStatus.NOT_APPLICABLE)
        return
    rec["clf_v"] = knee_output.clf_v
    rec["clf_vdot"] = knee_output.clf_vdot
    rec["clf_bound"] = knee_output.clf_bound
    rec["delta"] = knee_output.delta
    rec["qp_status"] = int(knee_output.qp_status)
    rec["qp_iterations"] = knee_output.qp_iterations
    rec["solve_us"] = knee_output.solve_time_s * 1e6


def _pack_sensors(rec: np.ndarray, frame: SensorFrame) -> None:
    metas: list[SampleMeta | None] = [None, None, None, None]
    if frame.joints:
        metas[0] = next(iter(frame.joints.values())).meta
    if frame.load_cell is not None:
        rec["load_cell"] = frame.load_cell.as_array()
        metas[1] = frame.load_cell.meta
    if frame.insole is not None:
        ins = frame.insole
        n = min(N_INSOLE_CELLS, ins.cells_kpa.shape[0])
        rec["insole_cells_kpa"][:n] = ins.cells_kpa[:n]
        rec["insole_fz_n"] = ins.fz_n
        rec["insole_my_nm"] = ins.my_nm
        rec["insole_cop_m"] = (ins.cop_x_m, ins.cop_y_m)
        metas[2] = ins.meta
    if frame.imu is not None:
        rec["imu_quat_wxyz"] = frame.imu.quat_wxyz
        rec["imu_gyro_rad_s"] = frame.imu.gyro_rad_s
        rec["imu_accel_m_s2"] = frame.imu.accel_m_s2
        metas[3] = frame.imu.meta
    for i, meta in enumerate(metas):
        if meta is not None:
            rec["sensor_seq"][i] = meta.seq
            rec["sensor_t_sample_s"][i] = meta.t_sample_s
            rec["sensor_health"][i] = int(meta.health)


def _pack_devices(rec: np.ndarray, devices: tuple[DeviceHealth, ...]) -> None:
    for i, health in enumerate(devices[:MAX_DEVICES]):
        rec["device_health"][i] = int(health.health)
        rec["device_age_ms"][i] = health.age_s * 1e3
        rec["device_lost"][i] = health.lost
