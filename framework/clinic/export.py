"""Exporting a trial record for biomechanics tools: CSV, and C3D through ezc3d.

Frames are the recorded ticks, in order, at the loop's nominal rate (the ring
metadata's ``rate_hz``); the loop clock of every frame is the analog channel
``t_s``, so a gap (lost ticks) or jitter stays visible. C3D content:

- analog channels (one sample per frame, SCALE 1, OFFSET 0): torques (commanded,
  measured; knee and ankle, N m), the load cell (N, N m, sensor frame), the insole's
  vertical force, moment and CoP, and the joint angles and desired angles (rad);
- points ``KneeAngles`` and ``AnkleAngles`` (degrees, flexion in X, as pyCGM2 and
  Vicon write angles; listed under POINT:ANGLES).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from framework.trial.mcap_io import RecordData, read_record
from framework.trial.model import RECORD_FILE

FORMATS = ("csv", "c3d")


class ExportError(Exception):
    """The record cannot be exported (empty, unknown format)."""


@dataclass(frozen=True)
class Channel:
    label: str
    field: str
    column: int | None
    unit: str
    description: str


#: exported per-tick channels: (label, tick field, column, unit)
CHANNELS: tuple[Channel, ...] = (
    Channel("t_s", "t_s", None, "s", "loop clock"),
    Channel("knee_angle", "joint_pos_rad", 0, "rad", "knee angle (flexion +)"),
    Channel("ankle_angle", "joint_pos_rad", 1, "rad", "ankle angle (dorsiflexion +)"),
    Channel("knee_angle_desired", "desired_rad", 0, "rad", "desired knee angle"),
    Channel("ankle_angle_desired", "desired_rad", 1, "rad", "desired ankle angle"),
    Channel("knee_velocity", "joint_vel_rad_s", 0, "rad/s", "knee velocity"),
    Channel("ankle_velocity", "joint_vel_rad_s", 1, "rad/s", "ankle velocity"),
    Channel("knee_torque_cmd", "torque_cmd_nm", 0, "Nm", "knee torque after safety"),
    Channel("ankle_torque_cmd", "torque_cmd_nm", 1, "Nm", "ankle torque after safety"),
    Channel("knee_torque_meas", "joint_torque_meas_nm", 0, "Nm", "knee torque measured"),
    Channel("ankle_torque_meas", "joint_torque_meas_nm", 1, "Nm", "ankle torque measured"),
    Channel("loadcell_fx", "load_cell", 0, "N", "load cell Fx (sensor frame)"),
    Channel("loadcell_fy", "load_cell", 1, "N", "load cell Fy"),
    Channel("loadcell_fz", "load_cell", 2, "N", "load cell Fz"),
    Channel("loadcell_mx", "load_cell", 3, "Nm", "load cell Mx"),
    Channel("loadcell_my", "load_cell", 4, "Nm", "load cell My"),
    Channel("loadcell_mz", "load_cell", 5, "Nm", "load cell Mz"),
    Channel("insole_fz", "insole_fz_n", None, "N", "insole vertical force"),
    Channel("insole_my", "insole_my_nm", None, "Nm", "insole moment about the ankle"),
    Channel("insole_cop_x", "insole_cop_m", 0, "m", "insole centre of pressure x"),
    Channel("insole_cop_y", "insole_cop_m", 1, "m", "insole centre of pressure y"),
    Channel("phase", "phase", None, "1", "gait phase tau"),
    Channel("domain", "domain", None, "1", "0 stance, 1 non-stance"),
)
#: (label, tick field, column): angle points in degrees, flexion in X
ANGLE_POINTS = (("KneeAngles", "joint_pos_rad", 0), ("AnkleAngles", "joint_pos_rad", 1))


def channel_values(ticks: np.ndarray, channel: Channel) -> np.ndarray:
    column = ticks[channel.field]
    values = column if channel.column is None else column[:, channel.column]
    return np.asarray(values, dtype=np.float64)


def _load(trial_dir: Path) -> tuple[RecordData, float]:
    data = read_record(trial_dir / RECORD_FILE)
    if len(data.ticks) == 0:
        raise ExportError(f"{trial_dir}: the record holds no ticks")
    rate = float(data.ring_metadata().get("rate_hz") or 0.0)
    if rate <= 0:
        dt = np.diff(data.ticks["t_s"])
        dt = dt[np.isfinite(dt) & (dt > 0)]
        rate = float(1.0 / np.median(dt)) if dt.size else 1.0
    return data, rate


def export_csv(trial_dir: Path, out: Path) -> Path:
    data, _ = _load(trial_dir)
    columns = [channel_values(data.ticks, c) for c in CHANNELS]
    with out.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["seq", *[f"{c.label} [{c.unit}]" for c in CHANNELS]])
        for i, seq in enumerate(data.ticks["seq"].tolist()):
            writer.writerow([seq, *[repr(float(col[i])) for col in columns]])
    return out


def export_c3d(trial_dir: Path, out: Path) -> Path:
    import ezc3d

    data, rate = _load(trial_dir)
    ticks = data.ticks
    n = len(ticks)
    c3d = ezc3d.c3d()
    params = c3d["parameters"]
    params["POINT"]["RATE"]["value"] = [rate]
    params["POINT"]["LABELS"]["value"] = tuple(label for label, _, _ in ANGLE_POINTS)
    params["POINT"]["DESCRIPTIONS"]["value"] = tuple(
        f"{label[:-6].lower()} angle, degrees, flexion in X" for label, _, _ in ANGLE_POINTS)
    params["POINT"]["UNITS"]["value"] = ["deg"]
    points = np.zeros((4, len(ANGLE_POINTS), n))
    for i, (_, field, column) in enumerate(ANGLE_POINTS):
        points[0, i] = np.degrees(np.asarray(ticks[field][:, column], dtype=np.float64))
    points[3] = 1.0
    c3d["data"]["points"] = points
    params["ANALOG"]["RATE"]["value"] = [rate]
    params["ANALOG"]["LABELS"]["value"] = tuple(c.label for c in CHANNELS)
    params["ANALOG"]["DESCRIPTIONS"]["value"] = tuple(c.description for c in CHANNELS)
    params["ANALOG"]["UNITS"]["value"] = tuple(c.unit for c in CHANNELS)
    analogs = np.zeros((1, len(CHANNELS), n))
    for i, channel in enumerate(CHANNELS):
        analogs[0, i] = np.nan_to_num(channel_values(ticks, channel), nan=0.0)
    c3d["data"]["analogs"] = analogs
    c3d.add_parameter("POINT", "ANGLES", [label for label, _, _ in ANGLE_POINTS])
    c3d.add_parameter("SUBJECTS", "NAMES", [data.metadata.get("trial", {}).get("subject", "")])
    c3d.add_parameter("TRIAL", "ID", [data.metadata.get("trial", {}).get("trial_id", "")])
    c3d.write(str(out))
    return out


def export_trial(trial_dir: Path, fmt: str, out: Path | None = None) -> Path:
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format {fmt!r}: use one of {', '.join(FORMATS)}")
    target = out if out is not None else trial_dir / f"export.{fmt}"
    target.parent.mkdir(parents=True, exist_ok=True)
    return export_csv(trial_dir, target) if fmt == "csv" else export_c3d(trial_dir, target)
