"""Cost of one force-sensing ID-CLF-QP controller update (estimation, model terms,
QP) over synthetic gait states, against the same-run floor (raw model terms plus
one raw native daqp call on the same problems), and every installed QP backend
against a reference solver (quadprog) on those problems.

Usage: python bench/controller_tick.py [--strides 6] [--rate 166]
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from framework.config.device import DeviceSpec  # noqa: E402
from framework.config.estimation import EstimationConfig  # noqa: E402
from framework.config.loader import load_data_file  # noqa: E402
from framework.config.subject import SubjectSpec  # noqa: E402
from framework.controller import ControlInputs, ControllerContext  # noqa: E402
from framework.estimation import Estimator  # noqa: E402
from framework.gait import load_gait  # noqa: E402
from framework.gaitfit import normative_angle  # noqa: E402
from framework.insole import insole_layout  # noqa: E402
from framework.model import DeviceModel  # noqa: E402
from framework.signals import (  # noqa: E402
    ImuSample,
    InsoleFrame,
    JointState,
    SampleMeta,
    SensorFrame,
    Wrench,
)
from plugins.id_clf_qp import IdClfQp  # noqa: E402
from plugins.qp_backends import make_backend  # noqa: E402

GAIT = ROOT / "configs/gaits/normative.yaml"


def synthetic_frames(device: DeviceSpec, subject: SubjectSpec, rate: float, strides: int,
                     seed: int = 0) -> list[SensorFrame]:
    """Normative kinematics plus noise; insole load with a heel-to-toe CoP; socket load."""
    rng = np.random.default_rng(seed)
    layout = insole_layout(device.foot.insole)
    stride = subject.stride_time_s
    weight = subject.mass_kg * 9.81
    n = int(strides * stride * rate)
    frames = []
    for i in range(n):
        t = i / rate
        s = (t / stride) % 1.0
        ds = 1e-4
        th, k, a = (float(normative_angle(j, np.array([s]))[0]) for j in ("thigh", "knee", "ankle"))
        kd, ad, thd = ((float(normative_angle(j, np.array([s + ds]))[0]) - v) / ds / stride
                       for j, v in (("knee", k), ("ankle", a), ("thigh", th)))
        meta = SampleMeta(t, t, i)
        joints = {"knee": JointState("knee", k + rng.normal(0, 0.003), kd + rng.normal(0, 0.05), 0.0, meta),
                  "ankle": JointState("ankle", a + rng.normal(0, 0.003), ad + rng.normal(0, 0.05), 0.0, meta)}
        stance = s < 0.6
        load = weight * math.sin(math.pi * s / 0.6) ** 0.5 if stance else 0.0
        cop = device.foot.heel_x_m + (s / 0.6) * (device.foot.toe_x_m - device.foot.heel_x_m) * 0.8
        w = np.exp(-((layout.x_m - cop) ** 2) / (2 * 0.04**2))
        cells = load * w / (w.sum() * layout.cell_area_m2) / 1000.0 + rng.normal(0, 0.2, layout.n_cells)
        insole = InsoleFrame(np.maximum(cells, 0.0), 0.0, 0.0, 0.0, 0.0, meta)
        pitch = -th + rng.normal(0, 0.005)
        imu = ImuSample(np.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0]),
                        np.array([0.0, -thd + rng.normal(0, 0.02), 0.0]), np.zeros(3), meta)
        lc = Wrench(rng.normal(20, 10), 0.0, -0.9 * load - 50.0 + rng.normal(0, 10), 0.0,
                    rng.normal(0, 5), 0.0, meta)
        frames.append(SensorFrame(t, joints, lc, insole, imu))
    return frames


def pct(values: list[float]) -> dict[str, float]:
    arr = np.array(values) * 1e6
    return {"p50": round(float(np.percentile(arr, 50)), 2), "p99": round(float(np.percentile(arr, 99)), 2)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--strides", type=int, default=6)
    parser.add_argument("--rate", type=float, default=166.0)
    args = parser.parse_args()
    device = load_data_file("devices", "ampro3", DeviceSpec, ROOT / "configs")
    subject = load_data_file("subjects", "subject1", SubjectSpec, ROOT / "configs")
    frames = synthetic_frames(device, subject, args.rate, args.strides)
    est = Estimator(device, str(GAIT), args.rate, EstimationConfig())
    ctrl = IdClfQp.from_params({}, "knee")
    assert isinstance(ctrl, IdClfQp)
    ctrl.configure(ControllerContext("knee", args.rate, device, subject, str(GAIT)))
    load_gait(GAIT)
    import daqp

    model = DeviceModel(device, include_armature=True)
    problems = []
    full: list[float] = []
    floor: list[float] = []
    failures = 0
    gc.collect()
    gc.freeze()
    for repeat in range(2):  # the first pass warms caches and captures the problems
        est.reset()
        ctrl.activate(est.update(frames[0]))
        for i, frame in enumerate(frames):
            t0 = time.perf_counter()
            state = est.update(frame)
            out = ctrl.update(ControlInputs(frame.t_s, 1 / args.rate, state, frame, {"ankle": 10.0}))
            dt = time.perf_counter() - t0
            if repeat == 0:
                failures += not out.ok
                problems.append((state, tuple(a.copy() for a in (
                    ctrl._h, ctrl._f, ctrl._lb, ctrl._ub, ctrl._a_eq, ctrl._b_eq, ctrl._a_in,
                    ctrl._b_in, ctrl.x_prev))))
                continue
            full.append(dt)
            # floor, interleaved so both see the same machine noise: raw model terms plus
            # one raw native daqp call on this tick's problem
            st, (h, f, lb, ub, a_eq, b_eq, a_in, b_in, _) = problems[i]
            a = np.vstack([a_eq, a_in])
            bu = np.concatenate([ub, b_eq, b_in])
            bl = np.concatenate([lb, b_eq, np.full(1, -1e30)])
            sense = np.concatenate([np.where(lb == ub, 5, 0), np.full(5, 5), np.zeros(1)]).astype(np.int32)
            t0 = time.perf_counter()
            model.compute(st.q, st.qd)
            daqp.solve(h, f, a, bu, bl, sense, eq_reduction=1)
            floor.append(time.perf_counter() - t0)
    # backends against the reference
    import qpsolvers

    names = ["daqp_native", *[s for s in ("daqp", "quadprog", "proxqp", "osqp", "clarabel")
                              if s in qpsolvers.available_solvers]]
    ref_backend = make_backend("quadprog", 10, 5, 1, warm_start=False)
    refs = [ref_backend.solve(p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], None).x
            for _, p in problems]
    backends: dict[str, dict[str, float]] = {}
    for name in names:
        b = make_backend(name, 10, 5, 1, warm_start=True)
        times, diff = [], 0.0
        for (_, p), ref in zip(problems, refs, strict=True):
            t0 = time.perf_counter()
            res = b.solve(p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8])
            times.append(time.perf_counter() - t0)
            if res.x is None or ref is None:
                diff = math.inf
            else:
                diff = max(diff, float(np.max(np.abs(res.x - ref))))
        backends[name] = {**pct(times), "max_abs_diff": diff}
    full_p, floor_p = pct(full), pct(floor)
    print(json.dumps({
        "controller_update_us": full_p,
        "floor_us": floor_p,
        "ratio_p99": round(full_p["p99"] / floor_p["p99"], 2),
        "backends": backends,
        "reference": "quadprog",
        "ticks": len(full),
        "failed_updates": failures,
        "rate_hz": args.rate,
    }))


if __name__ == "__main__":
    main()
