"""The record of the bipedal human's first strides, tick by tick (docs/decisions/biped.md, "What
the protocol's epsilon does to the first stride"): for comparing two prosthesis controllers on
the same body, seed and start, nothing tuned.

``python -m hal.sim.biped_trace seconds [--set path=value ...] [--landings]`` runs
configs/sim_biped_rubber_floor.yaml in lockstep and prints one JSON object: per prosthesis
stance (the human's ``ps`` domain) its start, length, knee angle against the gait's, the knee
command, the socket wrench, and the balance quantities at its end; and the first tick at which
each balance quantity leaves its band (:data:`BANDS`, from the first 0.5 s of the run); with
``--landings`` one row per prosthesis landing (:func:`landings`, biped.md "Seventh step").
"""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from framework.config.loader import load_config
from framework.loop import ControlLoop
from hal.sim.biped_human import _ANKLE, _HIP, _KNEE, _RES, GRAVITY

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sim_biped_rubber_floor.yaml"

#: Columns of one traced tick.
COLUMNS: tuple[str, ...] = (
    "t", "ps", "s", "knee", "knee_des", "knee_cmd", "ankle", "fx", "fz", "my",
    "prosthesis_fz", "human_fz", "hip_h", "torso", "vx", "xcom_minus_stance_ankle",
    "tau_res_hip", "tau_hip", "tau_knee", "tau_ankle", "res_hip", "hip", "human_knee", "human_fx")


def trace(seconds: float, overrides: list[str] | None = None) -> tuple[np.ndarray, str]:
    """Every control tick's row of :data:`COLUMNS` until the fall or ``seconds``; the fall."""
    config = load_config(CONFIG, [f"duration_s={seconds}", *(overrides or [])])
    loop = ControlLoop.from_config(config, telemetry=False)
    world = loop.services.get("sim").world  # type: ignore[union-attr]
    human = world.human
    body = human.body
    rows: list[list[float]] = []
    fall = ""
    seen = 0
    loop.services.start()
    loop.hal.start()
    try:
        for i in range(round(seconds / loop.dt)):
            keep = loop.tick(i, i * loop.dt, 0.0)
            rec = loop.rec
            q, v = body.q, body.v
            ground = human.ctx.ground.nominal_height(float(q[0]))
            hip_h = float(q[1]) - ground
            omega = float(np.sqrt(GRAVITY / max(hip_h, 0.1)))
            stance_x = human._prosthesis_ankle[0] if human.domain == "ps" else body.ankle_x()[0]
            xcom = float(q[0]) + float(v[0]) / omega   # extrapolated hip (Hof et al. 2005)
            rows.append([
                i * loop.dt, float(human.domain == "ps"), float(human._s),
                float(rec["true_q"][3]), float(rec["desired_rad"][0]), float(rec["torque_cmd_nm"][0]),
                float(rec["true_q"][4]), *[float(x) for x in human.coupling],
                float(human._prosthesis_fz), float(body.fz), hip_h, float(q[2]), float(v[0]),
                xcom - stance_x, *[float(x) for x in human.torque[[3, 0, 1, 2]]],
                float(q[_RES]), float(q[_HIP]), float(q[_KNEE]), float(body.forces[:, 0].sum())])
            _ = _ANKLE
            for event in loop.events[seen:]:
                if event["kind"] == "fall" and not fall:
                    fall = f"{event['detail']} at {i * loop.dt:.3f} s"
            seen = len(loop.events)
            if not keep or fall:
                break
    finally:
        loop.hal.stop()
        loop.services.stop()
    return np.array(rows), fall


def stances(data: np.ndarray) -> list[dict[str, Any]]:
    """One summary per prosthesis stance (a run of ``ps`` ticks)."""
    c = {name: k for k, name in enumerate(COLUMNS)}
    ps = data[:, c["ps"]] > 0.5
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ps.astype(int), [0]])))
    out = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        seg = data[a:b]
        err = seg[:, c["knee"]] - seg[:, c["knee_des"]]
        out.append({
            "start_s": round(float(seg[0, c["t"]]), 3), "length_s": round(float(seg[-1, c["t"]] - seg[0, c["t"]]), 3),
            "knee_max_rad": round(float(seg[:, c["knee"]].max()), 3),
            "knee_err_mean_rad": round(float(err.mean()), 3), "knee_err_max_rad": round(float(err.max()), 3),
            "knee_cmd_min_max_nm": [round(float(seg[:, c["knee_cmd"]].min()), 1),
                                    round(float(seg[:, c["knee_cmd"]].max()), 1)],
            "socket_fz_max_n": round(float(seg[:, c["fz"]].max()), 1),
            "socket_fz_min_n": round(float(seg[:, c["fz"]].min()), 1),
            "socket_my_min_max_nm": [round(float(seg[:, c["my"]].min()), 1), round(float(seg[:, c["my"]].max()), 1)],
            "residual_hip_tau_min_max_nm": [round(float(seg[:, c["tau_res_hip"]].min()), 1),
                                            round(float(seg[:, c["tau_res_hip"]].max()), 1)],
            "s_end": round(float(seg[-1, c["s"]]), 3),
            "end": {k: round(float(seg[-1, c[k]]), 3) for k in ("hip_h", "torso", "vx", "xcom_minus_stance_ankle")},
            "min_vx": round(float(seg[:, c["vx"]].min()), 3),
        })
    return out


def landings(data: np.ndarray) -> list[dict[str, Any]]:
    """One row per prosthesis landing after the run's first stance (biped.md, "Seventh step"):
    the knee, the prosthesis ankle ahead of the hip, the hip's speed and the extrapolated hip
    over that ankle at the strike; of the human stance before it the speed lost from its
    mid-stance peak (phase 0.5-0.8) to the strike, the most the prosthesis foot carried after
    its first 0.12 s (a mid-swing strike), and the control ticks of phase 0.3-0.9 in which its
    stance foot was off the floor (under 10 N) and where that began; ``last``: the run ended in
    that stance."""
    c = {name: k for k, name in enumerate(COLUMNS)}
    ps = data[:, c["ps"]] > 0.5
    edges = np.flatnonzero(np.diff(ps.astype(int))) + 1
    bounds = np.concatenate([[0], edges, [len(data)]])
    runs = list(itertools.pairwise(bounds.tolist()))
    out = []
    for i in range(1, len(runs)):
        a, _ = runs[i]
        if not ps[a]:
            continue
        h0, h1 = runs[i - 1]
        row, hs = data[a], data[h0:h1]
        omega = float(np.sqrt(GRAVITY / max(float(row[c["hip_h"]]), 0.1)))
        xcom = float(row[c["xcom_minus_stance_ankle"]])
        mid = hs[(hs[:, c["s"]] > 0.5) & (hs[:, c["s"]] < 0.8), c["vx"]]
        late = hs[hs[:, c["t"]] > hs[0, c["t"]] + 0.12, c["prosthesis_fz"]]
        body = (hs[:, c["s"]] > 0.3) & (hs[:, c["s"]] < 0.9)
        lifted = body & (hs[:, c["human_fz"]] < 10.0)   # the world's lift-off threshold
        out.append({
            "t_s": round(float(row[c["t"]]), 3), "knee_rad": round(float(row[c["knee"]]), 3),
            "ankle_ahead_m": round(float(row[c["vx"]]) / omega - xcom, 3),
            "vx_m_s": round(float(row[c["vx"]]), 3), "xcom_over_ankle_m": round(xcom, 3),
            "human_stance_s": round(float(hs[-1, c["t"]] - hs[0, c["t"]]), 3),
            "speed_drop_m_s": round(float(mid.max()) - float(row[c["vx"]]), 3) if mid.size else None,
            "prosthesis_fz_in_swing_n": round(float(late.max()), 1) if late.size else 0.0,
            "stance_foot_off_ticks": int(lifted.sum()),
            "stance_foot_off_at_s": round(float(hs[lifted, c["s"]][0]), 3) if lifted.any() else None,
            "last": i == len(runs) - 1,
        })
    return out


def first_departures(data: np.ndarray, bands: dict[str, float]) -> dict[str, float | None]:
    """When each balance quantity first leaves its first-0.5 s range by more than its band."""
    c = {name: k for k, name in enumerate(COLUMNS)}
    ref = data[data[:, c["t"]] < 0.5]
    out: dict[str, float | None] = {}
    for name, band in bands.items():
        col = data[:, c[name]]
        lo, hi = float(ref[:, c[name]].min()) - band, float(ref[:, c[name]].max()) + band
        hit = np.flatnonzero((col < lo) | (col > hi))
        out[name] = round(float(data[hit[0], c["t"]]), 3) if hit.size else None
    return out


#: How far a balance quantity may leave its range of the first 0.5 s (the walking start)
#: before it counts as departed: hip height 3 cm, torso 0.1 rad, speed 0.3 m/s, the
#: extrapolated hip over the stance ankle 0.1 m.
BANDS = {"hip_h": 0.03, "torso": 0.1, "vx": 0.3}


def main(argv: list[str]) -> None:
    seconds = float(argv[0]) if argv and not argv[0].startswith("-") else 4.0
    sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    data, fall = trace(seconds, sets)
    out = {"fall": fall, "reached_s": round(float(data[-1, 0]), 3), "stances": stances(data),
           "first_departure_s": first_departures(data, BANDS)}
    if "--landings" in argv:
        out["landings"] = landings(data)
    if "--dump" in argv:
        path = argv[argv.index("--dump") + 1]
        np.save(path, data)
        out["dump"] = path
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1:])
