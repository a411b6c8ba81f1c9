"""Diagnostic (not a test): safety events per class (knee / ankle, rate_limited / joint_limit)
of one simulated walk, or the toe scuffs of tests/sim/test_walking.py's 15-stride walk.

Usage: python tests/sim/ankle_events.py events TERRAIN DURATION [OVERRIDE...]
       python tests/sim/ankle_events.py scuffs TERRAIN [OVERRIDE...]
       python tests/sim/ankle_events.py phases TERRAIN DURATION [OVERRIDE...]
(phases: the events, plus per domain and phase decile after 3 s the knee error (measured -
desired, mean and rms), the ankle angle, the foot's true world pitch and both written torques)
Prints one JSON object. docs/decisions/walking.md, "Consistent limits, fifth pass".

A joint's rate event is a rising edge of "its written torque moved by the slew step" (the
safety layer's normal step, peak torque x dt / rise time); a joint's joint_limit event a
rising edge of "its position is past the soft limit (range minus margin)".
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from framework.config.loader import load_config
from framework.trial.executors import SAFETY_KINDS, simulate

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"


def _edges(mask: np.ndarray) -> int:
    m = mask.astype(bool)
    return int(np.sum(m[1:] & ~m[:-1]) + (1 if len(m) and m[0] else 0))


def events(terrain: str, duration: float, overrides: list[str], phases: bool = False) -> dict[str, object]:
    config = load_config(CONFIGS / f"sim_{terrain}.yaml", [
        f"duration_s={duration}", "scheduler.realtime=false", "dashboard.enabled=false",
        "recording.enabled=false", f"telemetry.name=ankle_events_{terrain}_{os.getpid()}",
        f"telemetry.capacity={int(duration * 200) + 100}", *overrides])
    ticks, evs, summary = simulate(config)
    dt = 1.0 / config.scheduler.rate_hz
    out: dict[str, object] = {"terrain": terrain, "overrides": overrides}
    kinds: dict[str, int] = {}
    for e in evs:
        if e["kind"] in SAFETY_KINDS or e["kind"] == "fall":
            kinds[e["kind"]] = kinds.get(e["kind"], 0) + 1
    out["events"] = kinds
    out["falls"] = [e["t"] for e in evs if e["kind"] == "fall"]
    cmd = ticks["torque_cmd_nm"]
    pos = ticks["joint_pos_rad"]
    dom = ticks["domain"].astype(int)
    for k, joint in enumerate(("knee", "ankle")):
        spec = getattr(config.device.joints, joint)
        peak = spec.torque_limit_nm * config.safety.torque_limit_scale
        step = (config.safety.torque_rate_limit_nm_s or peak / config.safety.torque_rise_time_s) * dt
        du = np.abs(np.diff(cmd[:, k], prepend=0.0))
        limited = np.abs(du - step) < 1e-6
        out[f"{joint}_rate"] = _edges(limited)
        if phases:  # where each rising edge is: domain, phase, ticks since the domain switched, step
            # asked, torque written last tick, position, velocity, insole Fz this and last tick
            switch = np.maximum.accumulate(np.where(np.diff(dom, prepend=dom[0]) != 0, np.arange(len(dom)), 0))
            rise = np.nonzero(limited & ~np.r_[False, limited[:-1]])[0]
            ctrl = ticks["torque_ctrl_nm"][:, k]
            prev = np.r_[0.0, cmd[:-1, k]]
            out[f"{joint}_rate_where"] = [[int(dom[i]), round(float(ticks["phase"][i]), 3), int(i - switch[i]),
                                           round(float(ctrl[i] - prev[i]), 1), round(float(prev[i]), 1),
                                           round(float(pos[i, k]), 3), round(float(ticks["joint_vel_rad_s"][i, k]), 2),
                                           round(float(ticks["est_ground"][i, 1]), 0),
                                           round(float(ticks["est_ground"][i - 1, 1]), 0)] for i in rise]
        lo = spec.position_min_rad + config.safety.joint_limit_margin_rad
        hi = spec.position_max_rad - config.safety.joint_limit_margin_rad
        out[f"{joint}_joint"] = _edges((pos[:, k] > hi) | (pos[:, k] < lo))
    ankle = pos[:, 1]
    lift = np.nonzero((dom[1:] != 0) & (dom[:-1] == 0))[0] + 1  # STANCE == 0
    out["ankle_max_rad"] = round(float(ankle.max()), 4)
    out["ankle_min_rad"] = round(float(ankle.min()), 4)
    out["ankle_at_lift_off_rad_median"] = round(float(np.median(ankle[lift])), 4) if len(lift) else None
    walking = summary.get("walking") or {}
    out["steps"] = walking.get("steps")
    rmse = walking.get("knee_rmse_rad") or {}
    out["knee_rmse_stance"] = round(float(rmse.get("stance", float("nan"))), 4)
    out["knee_rmse_swing"] = round(float(rmse.get("swing", float("nan"))), 4)
    if phases:
        out["phases"] = _phases(ticks, int(3.0 / dt))
    return out


def _phases(ticks: np.ndarray, start: int) -> dict[str, list[list[float]]]:
    t = ticks[start:]
    dom, tau = t["domain"].astype(int), t["phase"]
    err = t["joint_pos_rad"][:, 0] - t["desired_rad"][:, 0]
    foot = t["true_q"][:, 2] + t["true_q"][:, 3] + t["true_q"][:, 4]
    cols = (err, t["joint_pos_rad"][:, 1], foot, t["torque_cmd_nm"][:, 0], t["torque_cmd_nm"][:, 1])
    table: dict[str, list[list[float]]] = {}
    for d, name in ((0, "stance"), (1, "swing")):
        rows = []
        for k in range(10):
            m = (dom == d) & (tau >= k / 10) & ((tau < (k + 1) / 10) if k < 9 else (tau <= 1.0))
            if not m.any():
                continue
            rows.append([k / 10, int(m.sum()), round(float(np.sqrt(np.mean(err[m] ** 2))), 4),
                         *(round(float(np.mean(c[m])), 4) for c in cols)])
        table[name] = rows  # tau0, ticks, knee err rms, err mean, ankle, foot pitch, knee u, ankle u
    return table


def scuffs(terrain: str, overrides: list[str]) -> dict[str, object]:
    sys.path.insert(0, str(ROOT))
    from tests.sim.test_walking import STRIDES, check_walk, walk

    trial = walk(terrain, STRIDES, overrides)
    try:
        check_walk(trial)
        verdict = "passes"
    except AssertionError as e:
        verdict = f"fails: {e}"
    return {"check_walk": verdict, "terrain": terrain, "overrides": overrides, "strides": trial.strides, "scuffs": trial.scuffs,
            "bounces": trial.bounces, "falls": trial.falls,
            "knee_rmse": {str(k): round(v, 4) for k, v in trial.knee_rmse_rad.items()}}


if __name__ == "__main__":
    mode, terrain = sys.argv[1], sys.argv[2]
    if mode in ("events", "phases"):
        print(json.dumps(events(terrain, float(sys.argv[3]), sys.argv[4:], phases=mode == "phases")))
    else:
        print(json.dumps(scuffs(terrain, sys.argv[3:])))
