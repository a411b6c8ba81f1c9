"""Per-stride consistency of a gait file with a simulated walk (issue 15 item 1 diagnosis).

What the gait file assumes against what the walk did, per prosthesis step cycle of the record
(the estimator's domains): the stance phase's range and its coordinate at the detected foot
strike and lift-off (from the simulated truth, so estimation error is not in it), the time the
phase sat clipped at 1, the swing's real duration against the duration the estimator's
time phase used (read from the slope of tau) and the tau it reached at the foot strike, and the
swing knee: desired and actual peaks and when the lag first exceeded 0.1 rad.

    .venv/bin/python -m framework.gaitopt.diagnose configs/sim_rubber_floor.yaml \\
        --set gait=optimized_subject1 [--duration 40]

prints one JSON object (``summary`` and ``strides``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from framework.config.device import DeviceSpec
from framework.gait import Gait, StancePhase
from framework.signals import FloatArray

#: A swing lag this large counts as "the lag has started" (four times the protocol's epsilon
#: of 0.025 rad, so well above stride-to-stride noise).
LAG_RAD = 0.1
#: Stances and swings shorter than this are scuffs or bounces, not steps.
MIN_DOMAIN_S = 0.2


@dataclass(frozen=True)
class Stride:
    t_strike_s: float
    stance_s: float
    swing_s: float
    tau_at_strike: float           # estimator's stance tau on the first stance tick
    stance_clipped_s: float        # time the stance tau sat at 1 before lift-off
    x_at_strike_m: float           # true phase coordinate (hip over the sole point)
    x_at_lift_off_m: float
    pitch_at_strike_rad: float     # true socket (thigh) pitch
    pitch_at_lift_off_rad: float
    knee_at_lift_off_rad: float    # true knee angle
    swing_expected_s: float        # the duration the swing tau advanced over (1 / its slope)
    swing_tau_at_strike: float
    swing_knee_peak_desired_rad: float
    swing_knee_peak_rad: float
    swing_knee_peak_desired_t_s: float  # after lift-off
    swing_knee_peak_t_s: float
    swing_lag_max_rad: float       # largest desired - actual
    swing_lag_start_s: float       # first tick after lift-off with desired - actual > LAG_RAD
    stance_rmse_rad: float
    swing_rmse_rad: float


def phase_coordinate(q: FloatArray, device: DeviceSpec, phase: StancePhase) -> FloatArray:
    """The stance phase coordinate (hip or socket x over the sole point) of socket states
    ``q`` (n x 5: x, z, pitch, knee, ankle): the estimator's closed-form chain."""
    ls, lsh, h = device.links.socket.length_m, device.links.shank.length_m, device.foot.ankle_height_m
    pitch, knee, ankle = q[:, 2], q[:, 3], q[:, 4]
    sole_x = -ls * np.sin(pitch) - lsh * np.sin(pitch + knee) - h * np.sin(pitch + knee - ankle)
    return np.asarray(-sole_x + phase.thigh * np.sin(pitch))


def strides(ticks: np.ndarray, gait: Gait, device: DeviceSpec, skip_s: float = 3.0) -> list[Stride]:
    """Every complete stance + swing of the record after ``skip_s`` (the start-up)."""
    t = np.asarray(ticks["t_s"], dtype=np.float64)
    dom = np.asarray(ticks["domain"]).astype(np.int64)
    tau = np.asarray(ticks["phase"], dtype=np.float64)
    knee = np.asarray(ticks["joint_pos_rad"][:, 0], dtype=np.float64)
    want = np.asarray(ticks["desired_rad"][:, 0], dtype=np.float64)
    true_q = np.asarray(ticks["true_q"], dtype=np.float64)
    x = phase_coordinate(true_q, device, StancePhase(gait.phase))
    edges = np.flatnonzero(np.diff(dom)) + 1
    starts = [int(i) for i in edges if dom[i] == 0]
    out: list[Stride] = []
    for a, b in itertools.pairwise(starts):
        lift = [int(i) for i in edges if a < i < b and dom[i] == 1]
        if not lift:
            continue
        c = lift[0]
        stance_s, swing_s = t[c] - t[a], t[b] - t[c]
        if t[a] < skip_s or stance_s < MIN_DOMAIN_S or swing_s < MIN_DOMAIN_S or len(lift) > 1:
            continue  # a scuff splits the cycle: not a clean step
        st, sw = slice(a, c), slice(c, b)
        ts, tw = t[sw] - t[c], tau[sw]
        free = (tw > 0.0) & (tw < 1.0)
        slope = float(np.polyfit(ts[free], tw[free], 1)[0]) if np.count_nonzero(free) > 2 else math.nan
        lag = want[sw] - knee[sw]
        late = np.flatnonzero(lag > LAG_RAD)
        clipped = np.count_nonzero(tau[st] >= 1.0) * float(np.median(np.diff(t)))
        iw, ik = int(np.argmax(want[sw])), int(np.argmax(knee[sw]))
        out.append(Stride(
            t_strike_s=float(t[a]), stance_s=float(stance_s), swing_s=float(swing_s),
            tau_at_strike=float(tau[a]), stance_clipped_s=float(clipped),
            x_at_strike_m=float(x[a]), x_at_lift_off_m=float(x[c - 1]),
            pitch_at_strike_rad=float(true_q[a, 2]), pitch_at_lift_off_rad=float(true_q[c - 1, 2]),
            knee_at_lift_off_rad=float(true_q[c - 1, 3]),
            swing_expected_s=1.0 / slope if slope > 0.0 else math.nan,
            swing_tau_at_strike=float(tau[b - 1]),
            swing_knee_peak_desired_rad=float(want[sw][iw]), swing_knee_peak_rad=float(knee[sw][ik]),
            swing_knee_peak_desired_t_s=float(ts[iw]), swing_knee_peak_t_s=float(ts[ik]),
            swing_lag_max_rad=float(lag.max()),
            swing_lag_start_s=float(ts[late[0]]) if late.size else math.nan,
            stance_rmse_rad=float(np.sqrt(np.mean((knee[st] - want[st]) ** 2))),
            swing_rmse_rad=float(np.sqrt(np.mean((knee[sw] - want[sw]) ** 2)))))
    return out


def summary(rows: list[Stride], gait: Gait) -> dict[str, Any]:
    """Mean, sd, min and max of every stride field, and the gait file's own assumptions."""
    ph = gait.phase
    out: dict[str, Any] = {"strides": len(rows), "gait": {
        "stance_x_start_m": ph.stance_x_start_m, "stance_x_end_m": ph.stance_x_end_m,
        "stance_duration_s": ph.stance_duration_s, "non_stance_duration_s": ph.non_stance_duration_s,
        "stance_fraction": ph.stance_duration_s / (ph.stance_duration_s + ph.non_stance_duration_s)}}
    if not rows:
        return out
    for name in Stride.__dataclass_fields__:
        v = np.array([getattr(r, name) for r in rows], dtype=np.float64)
        v = v[np.isfinite(v)]
        if name == "t_strike_s" or not v.size:
            continue
        out[name] = {"mean": round(float(v.mean()), 4), "sd": round(float(v.std()), 4),
                     "min": round(float(v.min()), 4), "max": round(float(v.max()), 4), "n": int(v.size)}
    st = np.array([r.stance_s for r in rows])
    sw = np.array([r.swing_s for r in rows])
    out["stance_fraction_walked"] = round(float(np.mean(st / (st + sw))), 4)
    return out


def main(argv: list[str] | None = None) -> None:
    from pathlib import Path

    from framework.config.loader import load_config
    from framework.gait import load_gait, resolve_gait_path
    from framework.trial.executors import simulate

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--strides", action="store_true", help="every stride, not only the summary")
    args = ap.parse_args(argv)
    config = load_config(Path(args.config), [
        *args.overrides, f"duration_s={args.duration}", "scheduler.realtime=false", "dashboard.enabled=false",
        "recording.enabled=false", f"telemetry.name=diag{os.getpid()}", "telemetry.capacity=16384"])
    if config.gait is None:
        raise SystemExit("the run config has no gait file")
    ticks, _, result = simulate(config)
    gait = load_gait(resolve_gait_path(config.gait, config.base_dir or Path.cwd()))
    rows = strides(ticks, gait, config.device)
    out: dict[str, Any] = {"config": args.config, "overrides": args.overrides,
                           "walking": result.get("walking"), "summary": summary(rows, gait)}
    if args.strides:
        out["strides"] = [asdict(r) for r in rows]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
