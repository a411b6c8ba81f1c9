"""Does the knee QP's model predict the plant?  (docs/decisions/control.md, "modelcheck")

Lockstep trials through the shipped ``ControlLoop``; on the instances only, the knee
controller's ``update`` and the plant's ``step`` are wrapped, so each tick keeps the estimated
state and measured wrenches the QP used, its decision vector (the planned qdd), J_y, b_y and
its CLF numbers, and each plant sub-step the generalised forces the plant integrated (socket,
ground, motor, passive = friction + gear losses + stops with the linearly-implicit part).

The QP's plan for a tick is its decision vector's qdd; the plant's answer is its mean
acceleration over the tick, (qd(t + dt) - qd(t)) / dt. The QP's model is
D qdd + H (+ its friction with ``friction_model: device``) = B u + J_c^T lambda + J_f^T F_f with lambda fixed to the measured (F_z, M_y) and
the horizontal force held by the soft x row (force-sensing variant, stance), all three held
(holonomic variants, stance), or zero (non-stance). Given the torque the QP chose, its qdd is
that model's forward dynamics under those rows (checked per tick: ``reconstruction - plan``).
Each source of error is one input of that forward dynamics switched between what the QP had
and the truth, everything else held, both ways: ``QP's inputs, true X`` (what making X true
removes) and ``true inputs, QP's X`` (what X alone adds). Nothing of the shipped defaults
changes: whole-simulation experiments are ``--set`` overrides.

Prints one JSON object. ``--quick``: rubber floor, force-sensing QP, 6 s (about 5 s).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from framework.config.loader import load_config
from framework.estimation import FLAT_FOOT_RAD
from framework.loop import ControlLoop
from framework.model import DeviceModel
from framework.signals import Domain
from framework.trial.executors import SAFETY_KINDS
from plugins.id_clf_qp import IdClfQp

REPO = Path(__file__).resolve().parents[1]
Inputs = dict[str, Any]
Arrays = dict[str, np.ndarray]
COORDS = ("x", "z", "pitch", "knee", "ankle")
CASES: dict[str, tuple[str, list[str]]] = {
    "rubber_sensed": ("sim_rubber_floor.yaml", []),
    "rubber_no_sensor": ("sim_rubber_floor.yaml", ["controllers.knee.type=id_clf_qp_no_sensor"]),
    "rubber_estimate": ("sim_rubber_floor.yaml", ["controllers.knee.type=id_clf_qp_force_estimate"]),
    "sidewalk_opt_sensed": ("sim_sidewalk.yaml", ["gait=optimized_subject1_multicontact"]),
    "sidewalk_opt_no_sensor": ("sim_sidewalk.yaml", ["gait=optimized_subject1_multicontact",
                                                     "controllers.knee.type=id_clf_qp_no_sensor"]),
    "sidewalk_opt_estimate": ("sim_sidewalk.yaml", ["gait=optimized_subject1_multicontact",
                                                    "controllers.knee.type=id_clf_qp_force_estimate"]),
}


# ---------------------------------------------------------------------------- capture

@dataclass
class Capture:
    """Per tick (``tick``) and per plant sub-step (``sub``) values, and the run's objects."""

    tick: dict[str, list[Any]] = field(default_factory=dict)
    sub: dict[str, list[Any]] = field(default_factory=dict)
    events: list[tuple[str, str]] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    world: Any = None
    controller: Any = None
    source: str = ""

    @staticmethod
    def put(table: dict[str, list[Any]], **values: Any) -> None:
        for k, v in values.items():
            table.setdefault(k, []).append(np.array(v, dtype=float))

    def arrays(self) -> tuple[Arrays, Arrays]:
        return ({k: np.array(v) for k, v in self.tick.items()}, {k: np.array(v) for k, v in self.sub.items()})


def capture(config_name: str, overrides: list[str], duration_s: float) -> Capture:
    """Run one lockstep trial of ``configs/<config_name>`` with ``overrides`` and capture it."""
    config = load_config(REPO / "configs" / config_name, [
        *overrides, f"duration_s={duration_s}", "scheduler.realtime=false", "dashboard.enabled=false",
        "recording.enabled=false", "telemetry.name=modelcheck", "telemetry.capacity=16384"])
    loop = ControlLoop.from_config(config, telemetry=False)
    world = next(s.world for s in loop.services if getattr(s, "name", "") == "sim")
    plant = world.plant
    ctrl = loop.manager.slots["knee"].active
    if not isinstance(ctrl, IdClfQp):
        loop.close()
        raise ValueError(f"the knee controller is {type(ctrl).__name__}; model_check reads an ID-CLF-QP's plan")
    cap = Capture(world=world, controller=ctrl, source=str(getattr(type(ctrl), "force_source", "")))
    h = world.device.foot.ankle_height_m
    reflected = np.array(plant._reflected)
    step0, update0, drain0 = plant.step, ctrl.update, world.drain_events

    def step(dt: float) -> None:
        q0, qd0 = plant.q.copy(), plant.qd.copy()
        step0(dt)
        c = plant.contact
        fx, fz, my = c.fx, c.fz, c.my
        _x, _z, pitch, knee, ankle = q0.tolist()
        thigh = pitch + knee
        ls, lk = plant.socket_length_m, plant.shank_length_m
        rkx, rkz = -math.sin(thigh) * lk, -math.cos(thigh) * lk
        rbx, rbz = -math.sin(pitch) * ls + rkx, -math.cos(pitch) * ls + rkz
        # the ground wrench at the ankle as generalised forces (hal.sim.kernels.plant_forces)
        ground = np.array([fx, fz, my + rbz * fx - rbx * fz, my + rkz * fx - rkx * fz, -my])
        applied, qdd = plant.applied.copy(), plant.qdd.copy()
        # passive torque as integrated: the explicit part less the implicit damping's dt D qdd
        damping = (plant._arm[3:5] - reflected) / dt
        passive = plant.tau[3:5] - applied - ground[3:5] - dt * damping * qdd[3:5]
        foot = thigh - ankle
        my_sole = my + math.cos(foot) * h * fx - math.sin(foot) * h * fz
        cap.put(cap.sub, dt=dt, q0=q0, qd0=qd0, qdd=qdd, socket=plant.socket_wrench.copy(),
                ground_sole=[fx, fz, my_sole], applied=applied, passive=passive)

    def update(inputs: Any) -> Any:
        st = inputs.state
        truth = world.truth_now()
        n_sub = len(cap.sub.get("dt", []))
        out = update0(inputs)
        x = ctrl.last_x if out.ok and ctrl.last_x is not None else np.full(10, math.nan)
        cap.put(cap.tick, t=inputs.t_s, sub0=n_sub, q=st.q, qd=st.qd, stance=float(st.domain == Domain.STANCE),
                domain=int(st.domain), valid=float(st.valid), socket_meas=st.socket_wrench,
                ground_meas=st.ground, u_qp=out.torque_nm.get("knee", math.nan),
                u_ankle=float(inputs.known_torques_nm.get("ankle", 0.0)), x=x, ok=float(out.ok),
                clf_v=out.clf_v, clf_vdot=out.clf_vdot, clf_bound=out.clf_bound, delta=out.delta,
                true_q=truth["q"], true_qd=truth["qd"], true_fz=truth["ground"][1],
                ff_used=np.array(ctrl.last_ff), jy=np.array(ctrl._jy), out8=np.array(ctrl._ws_out),
                friction_qp=np.array(ctrl.last_friction_nm),
                fused=float(ctrl._fused_output))
        return out

    def drain() -> list[tuple[str, str]]:
        events = drain0()
        cap.events.extend(events)
        return events

    plant.step = step
    ctrl.update = update  # type: ignore[method-assign]
    world.drain_events = drain
    try:
        cap.summary = loop.run()
    finally:
        loop.close()
    return cap



# ---------------------------------------------------------------------------- the model

def pivot_rows(model: DeviceModel, q: np.ndarray, qd: np.ndarray, heel: float,
               toe: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(J_c, Jdot_c qd, r_x) at the point the sole rests on (``IdClfQp._contact``), model at q, qd."""
    jh, jd = model.J_h.copy(), model.Jdot_h_qd.copy()
    foot = q[2] + q[3] - q[4]
    if abs(foot) <= FLAT_FOOT_RAD:
        return jh, jd, 0.0
    px = heel if foot < 0 else toe
    rx, rz = px * math.cos(foot), -px * math.sin(foot)
    jp = jh.copy()
    jp[0] += rz * jh[2]
    jp[1] -= rx * jh[2]
    w = float(jh[2] @ qd)
    return jp, np.array([jd[0] + rz * jd[2] - w * w * rx, jd[1] - rx * jd[2] - w * w * rz, jd[2]]), rx


def forward(model: DeviceModel, inp: Inputs, heel: float, toe: float) -> np.ndarray:
    """qdd of ``model`` for one tick's inputs: q, qd; motor, passive (knee, ankle); socket (F_f,
    world, about the socket origin); ground ``("full", (fx, fz, my))`` a known wrench at the sole
    point, ``("fz_my", (fz, my))`` measured normal force and moment with the x row held (the
    force-sensing QP in stance, its moment moved to the pivot as the QP does), ``("holonomic",
    None)`` all three rows held, ``("zero", None)``."""
    q, qd = inp["q"], inp["qd"]
    model.compute(q, qd)
    d, h = model.D.copy(), model.H.copy()
    tau = np.zeros(5)
    tau[:3] += inp["socket"]
    tau[3:] += inp["motor"] + inp["passive"]
    kind, g = inp["ground"]
    if kind == "full":
        return np.linalg.solve(d, tau + model.J_h.T @ np.asarray(g) - h)
    if kind == "zero":
        return np.linalg.solve(d, tau - h)
    jc, jdc, rx = pivot_rows(model, q, qd, heel, toe)
    if kind == "fz_my":
        fz, my = g
        tau += jc[1] * fz + jc[2] * (my + rx * fz)
        rows, rhs = jc[0:1], -jdc[0:1]
    else:
        rows, rhs = jc, -jdc
    n = rows.shape[0]
    kkt = np.zeros((5 + n, 5 + n))
    kkt[:5, :5], kkt[:5, 5:], kkt[5:, :5] = d, -rows.T, rows
    return np.linalg.solve(kkt, np.concatenate([tau - h, rhs]))[:5]


#: the switches of the decomposition: name -> the input keys switched
SWITCHES: dict[str, tuple[str, ...]] = {
    "state q, qd (estimator)": ("q", "qd"),
    "velocities qd (estimator)": ("qd",),
    "socket wrench F_f": ("socket",),
    "ground wrench (all)": ("ground",),
    "ground fz (insole)": ("ground_fz",),
    "ground my (insole)": ("ground_my",),
    "ground fx (unmeasured)": ("ground_fx",),
    "motor torque (QP's vs applied)": ("motor",),
    "friction + gear losses + stops": ("passive",),
}


#: the cumulative decomposition's order: sensors first, then what the model omits
SEQUENCE: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("state q, qd", ("q", "qd")), ("socket wrench F_f", ("socket",)), ("ground fz", ("ground_fz",)),
    ("ground my", ("ground_my",)), ("ground fx", ("ground_fx",)), ("motor torque", ("motor",)),
    ("friction + gear losses + stops", ("passive",)),
    ("ground wrench (the holonomic rows, or zero in non-stance, replaced)", ("ground",)))


def tick_inputs(T: Arrays, S: Arrays, k: int, source: str, heel: float,
                toe: float) -> tuple[Inputs, Inputs, Inputs]:
    """(the QP's inputs, the true inputs as the tick's sub-step means, the true inputs held at
    the first sub-step (zero-order hold)) of tick k; ``heel``, ``toe``: the foot's (device file)."""
    s0, s1 = int(T["sub0"][k]), int(T["sub0"][k + 1])
    stance = bool(T["stance"][k])
    # the QP's passive torque: none in the paper's model, its friction with friction_model: device
    qp: Inputs = {"q": T["q"][k], "qd": T["qd"][k], "motor": np.array([T["u_qp"][k], T["u_ankle"][k]]),
                  "passive": -T["friction_qp"][k]}
    if source == "sensed":
        g = T["ground_meas"][k]
        qp["socket"], qp["ground"] = T["socket_meas"][k], ("fz_my", (g[1], g[2])) if stance else ("zero", None)
    else:
        qp["socket"], qp["ground"] = T["ff_used"][k], ("holonomic", None) if stance else ("zero", None)
    sl = slice(s0, s1)
    true: Inputs = {"q": S["q0"][s0], "qd": S["qd0"][s0], "motor": S["applied"][sl].mean(0),
                    "passive": S["passive"][sl].mean(0), "socket": S["socket"][sl].mean(0),
                    "ground": ("full", S["ground_sole"][sl].mean(0))}
    held = dict(true, motor=S["applied"][s0], passive=S["passive"][s0], socket=S["socket"][s0],
                ground=("full", S["ground_sole"][s0]))
    q = true["q"]
    foot = float(q[2] + q[3] - q[4])
    px = 0.0 if abs(foot) <= FLAT_FOOT_RAD else (heel if foot < 0.0 else toe)
    qp["rz"] = true["rz"] = held["rz"] = -px * math.sin(foot)  # the pivot below the sole point
    return qp, true, held


def switch(a: Inputs, b: Inputs, keys: tuple[str, ...]) -> Inputs:
    """``a`` with ``keys`` taken from ``b``; ``ground_f*``: one component of the ground wrench
    between the measured (fz, my) form and a full wrench (no-op for the holonomic variants).

    The insole's moment is that of the normal pressures only; the horizontal force acts at the
    pivot, r_z below the sole point when the foot is rolled, so the full wrench's moment about
    the sole point is ``my_insole + r_z fx`` (``r_z``: the truth's pivot, ``tick_inputs``)."""
    out = dict(a)
    for key in keys:
        if not key.startswith("ground_"):
            out[key] = b[key]
            continue
        (ka, ga), (kb, gb) = a["ground"], b["ground"]
        if {ka, kb} != {"fz_my", "full"}:
            continue
        meas, full = (ga, gb) if ka == "fz_my" else (gb, ga)
        fx, fz, my = full
        mfz, mmy = meas
        rz = float(a["rz"])
        if ka == "fz_my":  # the QP's inputs with one true component
            if key == "ground_fx":
                out["ground"] = ("full", (fx, mfz, mmy + rz * fx))
            elif key == "ground_fz":
                out["ground"] = ("fz_my", (fz, mmy))
            else:
                out["ground"] = ("fz_my", (mfz, my - rz * fx))
        elif key == "ground_fx":  # the truth with fx held by the x row
            out["ground"] = ("fz_my", (fz, my - rz * fx))
        elif key == "ground_fz":
            out["ground"] = ("full", (fx, mfz, my))
        else:
            out["ground"] = ("full", (fx, fz, mmy + rz * fx))
    return out


def true_qdd(T: Arrays, S: Arrays, k: int) -> np.ndarray:
    """The plant's mean acceleration over tick k."""
    s0, s1 = int(T["sub0"][k]), int(T["sub0"][k + 1])
    dt = S["dt"][s0:s1]
    return np.asarray((S["qdd"][s0:s1] * dt[:, None]).sum(0) / dt.sum())


# ---------------------------------------------------------------------------- tables

def _rms(e: np.ndarray) -> dict[str, float]:
    return dict(zip(COORDS, (round(float(v), 2) for v in np.sqrt(np.nanmean(e * e, axis=0))), strict=True))


def analyse(cap: Capture, t_from: float = 0.0, t_to: float = math.inf,
            after_lift_off: tuple[float, float] | None = None) -> dict[str, Any]:
    """Per domain: RMS prediction errors of every row (rad/s^2, m/s^2), the output
    acceleration's error split by coordinate (J_y (plan - plant)), and Vdot. ``after_lift_off``
    (a, b): non-stance ticks a to b seconds after the lift-off only (stance ticks dropped)."""
    T, S = cap.arrays()
    since = np.full(len(T["t"]), math.inf)
    last = -math.inf
    for k in range(len(T["t"])):
        if k and T["domain"][k] != T["domain"][k - 1] and not T["stance"][k]:
            last = T["t"][k]
        since[k] = T["t"][k] - last
    world = cap.world
    nominal = DeviceModel(world.device, include_armature=True)
    plant_model = DeviceModel(world.plant_device, include_armature=True)
    bare = DeviceModel(world.device, include_armature=False)
    heel, toe = world.device.foot.heel_x_m, world.device.foot.toe_x_m
    rows: dict[str, list[np.ndarray]] = {}
    dom: list[int] = []
    out_err: list[np.ndarray] = []
    vdot: list[tuple[float, float, float, float]] = []

    def put(name: str, e: np.ndarray) -> None:
        rows.setdefault(name, []).append(e)

    for k in range(len(T["t"]) - 1):
        if not (T["ok"][k] and T["valid"][k]) or not (t_from <= T["t"][k] < t_to):
            continue
        if T["domain"][k + 1] != T["domain"][k]:
            continue  # a domain switch between the plan and the answer
        if after_lift_off is not None and (T["stance"][k] or not after_lift_off[0] <= since[k] < after_lift_off[1]):
            continue
        a = true_qdd(T, S, k)
        qp, true, held = tick_inputs(T, S, k, cap.source, heel, toe)
        plan = T["x"][k][:5]
        dom.append(int(T["stance"][k]))
        put("QP plan (decision vector)", plan - a)
        put("reconstruction - plan", forward(nominal, qp, heel, toe) - plan)
        put("all true, nominal model", forward(nominal, true, heel, toe) - a)
        put("all true, plant's parameters", forward(plant_model, true, heel, toe) - a)
        put("all true, no armature in model", forward(bare, true, heel, toe) - a)
        put("all true, forces held at the tick's start (ZOH)", forward(nominal, held, heel, toe) - a)
        for name, keys in SWITCHES.items():
            put(f"QP's inputs, true {name}", forward(nominal, switch(qp, true, keys), heel, toe) - a)
            put(f"true inputs, QP's {name}", forward(nominal, switch(true, qp, keys), heel, toe) - a)
        step = qp  # cumulative: the QP's inputs made true one after another (SEQUENCE order)
        for name, keys in SEQUENCE:
            step = switch(step, true, keys)
            put(f"cumulative: + true {name}", forward(nominal, step, heel, toe) - a)
        jy = T["jy"][k]
        out_err.append(jy * (plan - a))  # the output acceleration's error, per coordinate
        if T["stance"][k]:
            # an alternative stance model, not the QP's: its inputs with the foot held by all three
            # rows (the measured F_z, M_y dropped), to see what a rigid-foot row would predict
            rigid = forward(nominal, dict(qp, ground=("holonomic", None)), heel, toe) - a
            put("alternative: QP's inputs, rigid foot (3 rows)", rigid)
            put("alternative: rigid foot, output accel error J_y (alt - plant)", np.full(5, float(jy @ rigid)))
            put("alternative: rigid foot, true friction", forward(
                nominal, dict(switch(qp, true, ("passive",)), ground=("holonomic", None)), heel, toe) - a)
        else:
            for name in ("alternative: QP's inputs, rigid foot (3 rows)",
                         "alternative: rigid foot, output accel error J_y (alt - plant)",
                         "alternative: rigid foot, true friction"):
                put(name, np.full(5, math.nan))
        _y, _ydot, _yd, _ydv, by, _v, lf, lg = T["out8"][k]
        vdot.append((T["clf_vdot"][k], lf + lg * (float(jy @ a) + by), T["clf_bound"][k], T["delta"][k]))
    d = np.array(dom)
    result: dict[str, Any] = {}
    for label, mask in (("stance", d == 1), ("non_stance", d == 0)):
        res: dict[str, Any] = {"ticks": int(mask.sum())}
        if mask.sum():
            for name, e in rows.items():
                sel = np.array(e)[mask]
                if np.isfinite(sel).any():
                    res[name] = _rms(sel)
            oe = np.array(out_err)[mask]
            res["output accel error J_y (plan - plant) per coordinate"] = _rms(oe)
            res["output accel error total"] = round(float(np.sqrt(np.mean(oe.sum(1) ** 2))), 2)
            v = np.array(vdot)[mask]
            res["vdot"] = {
                "predicted_mean": round(float(v[:, 0].mean()), 2),
                "plant_mean": round(float(v[:, 1].mean()), 2),
                "rms_error": round(float(np.sqrt(np.mean((v[:, 0] - v[:, 1]) ** 2))), 2),
                "predicted_meets_bound": round(float(np.mean(v[:, 0] <= v[:, 2] + 1e-6)), 3),
                "plant_meets_bound": round(float(np.mean(v[:, 1] <= v[:, 2])), 3),
                "plant_meets_bound_when_delta_0": round(float(np.mean(v[v[:, 3] < 1e-9, 1]
                                                                      <= v[v[:, 3] < 1e-9, 2])), 3)}
        result[label] = res
    return result


def outcome(cap: Capture) -> dict[str, Any]:
    """Falls, safety actions and knee RMSE of the run (the loop's own summary)."""
    events = cap.summary.get("safety_events", [])
    walking = cap.summary.get("walking", {})
    return {"falls": [d for k, d in cap.events if k in ("fall", "fall_warning")],
            "safety_actions": sum(1 for e in events if e.get("kind") in SAFETY_KINDS),
            "knee_rmse_rad": walking.get("knee_rmse_rad"), "stop_reason": cap.summary.get("stop_reason", "")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", action="append", choices=sorted(CASES))
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--set", action="append", default=[], help="a config override: the experiment")
    ap.add_argument("--window", nargs=2, type=float, default=None, help="analyse t in [a, b) only")
    ap.add_argument("--after-lift-off", nargs=2, type=float, default=None,
                    help="analyse non-stance ticks a to b s after lift-off only")
    ap.add_argument("--quick", action="store_true", help="rubber floor, force-sensing QP, 6 s")
    args = ap.parse_args()
    cases = ["rubber_sensed"] if args.quick else (args.case or sorted(CASES))
    duration = 6.0 if args.quick else args.duration
    result: dict[str, Any] = {"bench": "model_check", "duration_s": duration, "overrides": args.set, "cases": {}}
    t0 = time.perf_counter()
    for name in cases:
        cfg, over = CASES[name]
        cap = capture(cfg, [*over, *args.set], duration)
        lo, hi = args.window if args.window else (0.0, math.inf)
        after = (args.after_lift_off[0], args.after_lift_off[1]) if args.after_lift_off else None
        result["cases"][name] = {**outcome(cap), **analyse(cap, lo, hi, after)}
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
