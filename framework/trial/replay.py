"""Replay: run a recorded sensor stream through a controller offline.

The estimator and the controllers are rebuilt from the config stored in the
trial (the knee slot set to the requested controller), and fed, tick by tick,
the sensor frames rebuilt from the record's full-precision sensor fields.
Nothing acts on a plant, so the replayed controller sees exactly what the
recorded one saw; through the same controller this reproduces the recorded
controller torques (``torque_ctrl_nm``) to rounding.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from framework.config.loader import apply_overrides, validate_plugins
from framework.config.models import RunConfig
from framework.controller import ControlInputs
from framework.loop import build_estimator
from framework.manager import ControllerManager
from framework.registry import Registry, default_registry
from framework.safety import SafetyLayer
from framework.signals import (
    JOINT_NAMES,
    NO_SAMPLE,
    DeviceHealth,
    Health,
    ImuSample,
    InsoleFrame,
    JointState,
    QpStatus,
    SampleMeta,
    SensorFrame,
    Wrench,
)
from framework.telemetry.record import INPUTS
from framework.trial.mcap_io import read_record
from framework.trial.model import load_trial_info
from framework.trial.scoring import STANCE, SWING

log = logging.getLogger(__name__)
KNEE_SLOT = "knee"


class ReplayError(Exception):
    """The trial cannot be replayed through the requested controller."""


def _meta(rec: np.ndarray, index: int) -> SampleMeta | None:
    seq = int(rec["sensor_seq"][index])
    t_sample = float(rec["sensor_t_sample_s"][index])
    if seq < 0 and t_sample == -math.inf:
        return NO_SAMPLE  # the device existed but had not delivered yet
    if seq < 0:
        return None  # no such input in this tick
    return SampleMeta(t_sample, float(rec["t_s"]), seq, Health(int(rec["sensor_health"][index])))


def frame_from_tick(rec: np.ndarray, device_names: list[str]) -> SensorFrame:
    """The :class:`SensorFrame` the loop saw at this tick, rebuilt from the record."""
    t = float(rec["t_s"])
    joints: dict[str, JointState] = {}
    joint_meta = _meta(rec, INPUTS.index("joints"))
    if joint_meta is not None:
        for i, name in enumerate(JOINT_NAMES):
            joints[name] = JointState(name, float(rec["joint_pos_rad"][i]), float(rec["joint_vel_rad_s"][i]),
                                      float(rec["joint_torque_meas_nm"][i]), joint_meta)
    load_meta = _meta(rec, INPUTS.index("load_cell"))
    load_cell = None
    if load_meta is not None:
        fx, fy, fz, mx, my, mz = (float(v) for v in rec["load_cell"])
        load_cell = Wrench(fx, fy, fz, mx, my, mz, load_meta)
    insole_meta = _meta(rec, INPUTS.index("insole"))
    insole = None
    if insole_meta is not None:
        cop = rec["insole_cop_m"]
        insole = InsoleFrame(np.array(rec["insole_cells_kpa"], dtype=np.float64), float(rec["insole_fz_n"]),
                             float(rec["insole_my_nm"]), float(cop[0]), float(cop[1]), insole_meta)
    imu_meta = _meta(rec, INPUTS.index("imu"))
    imu = None
    if imu_meta is not None:
        imu = ImuSample(np.array(rec["imu_quat_wxyz"], dtype=np.float64),
                        np.array(rec["imu_gyro_rad_s"], dtype=np.float64),
                        np.array(rec["imu_accel_m_s2"], dtype=np.float64), imu_meta)
    devices = tuple(
        DeviceHealth(name, Health(int(rec["device_health"][i])), 0.0, float(rec["device_age_ms"][i]) / 1e3,
                     0, int(rec["device_lost"][i]), 0)
        for i, name in enumerate(device_names) if int(rec["device_health"][i]) != 255)
    return SensorFrame(t, joints, load_cell, insole, imu, devices)


def replay_config(stored: dict[str, Any], controller: str, overrides: list[str],
                  registry: Registry) -> RunConfig:
    """The stored config with the knee slot set to ``controller``, then ``overrides``."""
    data = dict(stored)
    slots = dict(data.get("controllers", {}).get("slots", {}))
    if KNEE_SLOT not in slots:
        raise ReplayError(f"the trial has no '{KNEE_SLOT}' controller slot (slots: {sorted(slots)})")
    knee = dict(slots[KNEE_SLOT])
    if knee.get("type") != controller:
        alternatives = {a["type"]: a.get("params", {}) for a in knee.get("alternatives", [])}
        knee["params"] = alternatives.get(controller, {})
        knee["alternatives"] = [a for a in knee.get("alternatives", []) if a["type"] != controller]
        knee["type"] = controller
    slots[KNEE_SLOT] = knee
    data["controllers"] = {**data["controllers"], "slots": slots}
    data = apply_overrides(data, overrides)
    try:
        config = RunConfig.model_validate(data)
    except ValueError as exc:
        raise ReplayError(f"replay config is invalid: {exc}") from exc
    try:
        validate_plugins(config, registry)
    except Exception as exc:
        raise ReplayError(f"cannot replay through '{controller}': {exc}") from exc
    return config


@dataclass
class ReplayResult:
    trial_id: str
    controller: str
    recorded_controller: str
    ticks: int
    max_abs_diff_nm: dict[str, float]
    rms_diff_nm: dict[str, float]
    recorded_rms_nm: dict[str, float]
    replayed_rms_nm: dict[str, float]
    #: None where the trial has no tick in that domain
    mean_diff_by_domain_nm: dict[str, float | None]
    fallback_ticks: int
    qp_status: dict[str, int]
    estimate_max_diff: float
    gaps: int
    torques_file: str = ""
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _present_inputs(ticks: np.ndarray) -> frozenset[str]:
    present = np.asarray((ticks["sensor_seq"] >= 0).any(axis=0))
    return frozenset(["joints", *(name for i, name in enumerate(INPUTS) if bool(present[i]))])


def run_replay(config: RunConfig, ticks: np.ndarray, device_names: list[str],
               registry: Registry) -> tuple[np.ndarray, np.ndarray, list[int], int]:
    """Feed every tick to a fresh estimator and controller manager.

    Returns replayed torques (n, 2), estimated q (n, 5), knee QP status per tick and
    the number of ticks on which a fallback ran.
    """
    estimator = build_estimator(config)
    manager = ControllerManager(config, registry)
    joints = tuple(j for j in JOINT_NAMES if j in manager.joint_names()) or JOINT_NAMES
    safety = SafetyLayer(config.safety, config.hal, config.device, joints, config.scheduler.rate_hz,
                         _present_inputs(ticks))
    dt = 1.0 / config.scheduler.rate_hz
    torques = np.zeros((len(ticks), len(JOINT_NAMES)))
    q = np.zeros((len(ticks), 5))
    status: list[int] = []
    fallback_ticks = 0
    # the slew window is measured from what the trial wrote last tick (the loop's applied_nm):
    # replay is open loop on the recorded frames, so that is what the recorded drives had
    applied: dict[str, float] = dict.fromkeys(joints, 0.0)  # the safety layer's start: nothing written
    for i, rec in enumerate(ticks):
        frame = frame_from_tick(rec, device_names)
        state = estimator.update(frame)
        if i == 0:
            manager.activate(state)
        decision = manager.update(ControlInputs(frame.t_s, dt, state, frame, {}, applied),
                                  safety.check_inputs(frame).unusable)
        torques[i] = [decision.torques.get(j, 0.0) for j in JOINT_NAMES]
        applied = {j: float(rec["torque_cmd_nm"][k]) for k, j in enumerate(JOINT_NAMES) if j in joints}
        q[i] = state.q
        knee = decision.outputs.get(KNEE_SLOT)
        status.append(int(knee.qp_status) if knee is not None else int(QpStatus.NOT_APPLICABLE))
        fallback_ticks += bool(decision.fallback_slots)
    manager.deactivate()
    return torques, q, status, fallback_ticks


def _per_joint(values: np.ndarray) -> dict[str, float]:
    return {name: float(values[i]) for i, name in enumerate(JOINT_NAMES)}


def replay_trial(trial_dir: Path, controller: str, overrides: list[str] | None = None,
                 registry: Registry | None = None) -> ReplayResult:
    """Replay ``trial_dir`` through knee controller ``controller``; saves the torques to
    ``replay-<controller>.npz`` in the trial directory and returns the comparison."""
    registry = registry or default_registry()
    info = load_trial_info(trial_dir)
    data = read_record(trial_dir / info.record_file)
    ticks = data.ticks
    if len(ticks) == 0:
        raise ReplayError(f"trial {trial_dir} has no recorded ticks")
    config = replay_config(info.config, controller, overrides or [], registry)
    notes = []
    if not data.complete:
        notes.append(f"the record is cut or damaged ({data.error or 'no footer'}): "
                     f"replayed the {len(ticks)} ticks it holds")
    gaps = int(np.count_nonzero(np.diff(ticks["seq"].astype(np.int64)) != 1))
    if gaps or int(ticks["seq"][0]) != 0:
        notes.append("the record has gaps or starts late: estimator and controller state may differ")
    if any(e["kind"] in ("swap", "params_applied") for e in data.events):
        notes.append("the trial had swaps or gain changes: the replay uses one controller throughout")
    device_names = list(info.ring.get("devices", []))
    torques, q, status, fallback_ticks = run_replay(config, ticks, device_names, registry)
    recorded = ticks["torque_ctrl_nm"].astype(np.float64)
    diff = torques - recorded
    domains = ticks["domain"].astype(np.int64)
    by_domain = {name: float(np.mean(diff[domains == d, 0])) if np.any(domains == d) else None
                 for name, d in (("stance", STANCE), ("swing", SWING))}
    out = trial_dir / f"replay-{controller}.npz"
    np.savez_compressed(out, seq=ticks["seq"], t_s=ticks["t_s"], recorded_nm=recorded, replayed_nm=torques)
    return ReplayResult(
        trial_id=info.trial_id, controller=controller,
        recorded_controller=info.controllers.get(KNEE_SLOT, ""), ticks=len(ticks),
        max_abs_diff_nm=_per_joint(np.max(np.abs(diff), axis=0)),
        rms_diff_nm=_per_joint(np.sqrt(np.mean(diff**2, axis=0))),
        recorded_rms_nm=_per_joint(np.sqrt(np.mean(recorded**2, axis=0))),
        replayed_rms_nm=_per_joint(np.sqrt(np.mean(torques**2, axis=0))),
        mean_diff_by_domain_nm=by_domain, fallback_ticks=fallback_ticks,
        qp_status={QpStatus(s).name.lower(): n for s, n in sorted(Counter(status).items())},
        estimate_max_diff=float(np.nanmax(np.abs(q - ticks["q"]))) if len(q) else 0.0,
        gaps=gaps, torques_file=str(out), notes=notes)
