"""Cost of one force-sensing ID-CLF-QP controller update (estimation, model terms,
QP) over synthetic gait states, against the same-run floor (the raw Pinocchio
model terms plus one raw native daqp call on the same problems), and every
installed QP backend against a reference solver (quadprog) on those problems.

The full update and the floor are measured tick by tick, interleaved, so both
see the same machine noise (the machine is shared: read the ratios). The
breakdown splits the measured update into the estimator, the controller's model
terms (``DeviceModel.compute`` timed on the same state), the QP solve (the
controller's own ``solve_time_s``) and the rest (assembly and per-tick overhead).

Usage: python bench/controller_tick.py [--strides 30] [--rate 166] [--priority N] [--cpu K] [--profile]
       [--floor c|python] [--numpy] [--friction-model device] [--position-barrier]
``--numpy`` runs the controller and the estimator without their compiled parts (the ID-CLF-QP's
``kernel: false``, the estimator's and the insole scan's ``compiled=False``; the same bits), for a
same-tree A/B.
``--priority`` / ``--cpu`` apply the control loop's own real-time settings (SCHED_FIFO,
affinity; ``framework.scheduler``) to the measurement, as a deployed loop runs; off by
default, since on a shared machine they take a core from everyone else. ``--profile`` adds
a cProfile pass over the same states (estimator + update per tick; own and cumulative
microseconds per tick of the top entries; cProfile inflates small Python calls and charges
numpy's C time to its caller, so read the ranking).
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import resource
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import pinocchio as pin  # noqa: E402

from framework.config.device import DeviceSpec  # noqa: E402
from framework.config.estimation import EstimationConfig  # noqa: E402
from framework.config.loader import load_data_file  # noqa: E402
from framework.config.models import RealtimeSettings, SafetyConfig  # noqa: E402
from framework.config.subject import SubjectSpec  # noqa: E402
from framework.controller import ControlInputs, ControllerContext  # noqa: E402
from framework.estimation import Estimator  # noqa: E402
from framework.insole import insole_layout  # noqa: E402
from framework.limits import joint_limits  # noqa: E402
from framework.model import NQ, PLANAR_ROWS, DeviceModel  # noqa: E402
from framework.normative import normative_angle  # noqa: E402
from framework.scheduler import apply_realtime_settings  # noqa: E402
from framework.signals import (  # noqa: E402
    ImuSample,
    InsoleFrame,
    JointState,
    SampleMeta,
    SensorFrame,
    Wrench,
)
from plugins.id_clf_qp import N_VAR, IdClfQp  # noqa: E402
from plugins.qp_backends import make_backend  # noqa: E402

GAIT = ROOT / "configs/gaits/normative.yaml"
#: issue 13 target 3: update p99 <= 60 us and p50, p99 each <= 2.5x the same-run floor
TARGET_P99_US = 60.0
TARGET_RATIO = 2.5
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def synthetic_frames(device: DeviceSpec, subject: SubjectSpec, rate: float, strides: int,
                     seed: int = 0) -> list[SensorFrame]:
    """Normative kinematics plus noise; insole load with a heel-to-toe CoP; socket load."""
    rng = np.random.default_rng(seed)
    layout = insole_layout(device.foot.insole)
    stride = subject.stride_time_s
    weight = subject.mass_kg * 9.81
    n = int(strides * stride * rate)
    t_all = np.arange(n) / rate
    s_all = (t_all / stride) % 1.0
    ds = 1e-4
    ang = {j: normative_angle(j, s_all) for j in ("thigh", "knee", "ankle")}
    vel = {j: (normative_angle(j, s_all + ds) - ang[j]) / ds / stride for j in ang}
    frames = []
    for i in range(n):
        t, s = float(t_all[i]), float(s_all[i])
        th, k, a = float(ang["thigh"][i]), float(ang["knee"][i]), float(ang["ankle"][i])
        kd, ad, thd = float(vel["knee"][i]), float(vel["ankle"][i]), float(vel["thigh"][i])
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
        lc = Wrench(float(rng.normal(20, 10)), 0.0, float(-0.9 * load - 50.0 + rng.normal(0, 10)), 0.0,
                    float(rng.normal(0, 5)), 0.0, meta)
        frames.append(SensorFrame(t, joints, lc, insole, imu))
    return frames


def pct(values_s: list[float] | np.ndarray) -> dict[str, float]:
    arr = np.asarray(values_s) * 1e6
    return {"p50": round(float(np.percentile(arr, 50)), 2), "p99": round(float(np.percentile(arr, 99)), 2)}


class RawFloor:
    """The floor: the raw Pinocchio calls behind the model terms (no copies, no wrapper)
    plus one raw native daqp solve (cold, forced equality reduction) of a captured problem:
    ``solver="c"`` calls daqp's C entry point on the problem in place (``DaqpC``, as the
    controller's backend does), ``"python"`` calls ``daqp.solve`` (the floor before the
    backend called the C entry point; the only one for code without ``DaqpC``)."""

    def __init__(self, model: DeviceModel, solver: str = "c") -> None:
        import daqp

        import plugins.qp_backends as backends

        self.solve = daqp.solve
        self.model = model.model
        self.data = self.model.createData()
        self.socket, self.sole = int(model.frames.socket), int(model.frames.sole)
        self.c: Any = None
        if solver == "c" and hasattr(backends, "DaqpC"):
            probe = backends.DaqpNative(N_VAR, NQ, 1, False)
            self.c = backends.DaqpC.load(probe.A.copy(), probe.bu.copy(), probe.bl.copy(), probe.sense.copy(),
                                         N_VAR)
        self.solver = "daqp_quadprog (C)" if self.c is not None else "daqp.solve"

    def prepare(self, qp: tuple[np.ndarray, ...]) -> None:
        """Point the C solver at the captured problem (outside the timed region)."""
        if self.c is not None:
            self.c.point_at(*qp)

    def run(self, q: np.ndarray, qd: np.ndarray, qp: tuple[np.ndarray, ...]) -> None:
        m, d = self.model, self.data
        pin.crba(m, d, q)
        pin.nonLinearEffects(m, d, q, qd)
        pin.computeJointJacobiansTimeVariation(m, d, q, qd)
        pin.updateFramePlacements(m, d)
        pin.getFrameJacobian(m, d, self.socket, _LWA)
        pin.getFrameJacobian(m, d, self.sole, _LWA)
        pin.getFrameJacobianTimeVariation(m, d, self.sole, _LWA)[PLANAR_ROWS] @ qd
        if self.c is not None:
            self.c.solve(qp[0], qp[1])
        else:
            h, f, a, bu, bl, sense = qp
            self.solve(h, f, a, bu, bl, sense, eq_reduction=1)


def written(out: Any, applied: dict[str, float]) -> dict[str, float]:
    """What the safety layer would have written: the update's torque (within its limits by
    construction), or the last one held when the update failed."""
    u = out.torque_nm.get("knee", math.nan)
    return {"knee": u} if math.isfinite(u) else applied


def capture_problem(ctrl: IdClfQp) -> tuple[np.ndarray, ...]:
    """The last QP in daqp's form (H, f, A, bu, bl, sense), copied."""
    lb, ub = ctrl._lb, ctrl._ub
    a = np.vstack([ctrl._a_eq, ctrl._a_in])
    bu = np.concatenate([ub, ctrl._b_eq, ctrl._b_in])
    bl = np.concatenate([lb, ctrl._b_eq, np.full(ctrl._b_in.size, -1e30)])
    sense = np.concatenate([np.where(lb == ub, 5, 0), np.full(ctrl._b_eq.size, 5),
                            np.zeros(ctrl._b_in.size)]).astype(np.int32)
    return ctrl._h.copy(), ctrl._f.copy(), a, bu, bl, sense


def generic_problem(ctrl: IdClfQp) -> tuple[np.ndarray, ...]:
    """The last QP in the backend-independent form (H, f, lb, ub, A_eq, b_eq, a_in, b_in, x0)."""
    return tuple(a.copy() for a in (ctrl._h, ctrl._f, ctrl._lb, ctrl._ub, ctrl._a_eq, ctrl._b_eq,
                                    ctrl._a_in, ctrl._b_in, ctrl.x_prev))


def compare_backends(problems: list[tuple[np.ndarray, ...]]) -> dict[str, dict[str, float]]:
    import qpsolvers

    names = ["daqp_native", *[s for s in ("daqp", "quadprog", "proxqp", "osqp", "clarabel")
                              if s in qpsolvers.available_solvers]]
    ref_backend = make_backend("quadprog", 10, 5, 1, warm_start=False)
    refs = [ref_backend.solve(p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], None).x for p in problems]
    out: dict[str, dict[str, float]] = {}
    for name in names:
        b = make_backend(name, 10, 5, 1, warm_start=True)
        times, diff = [], 0.0
        for p, ref in zip(problems, refs, strict=True):
            t0 = time.perf_counter()
            res = b.solve(p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8])
            times.append(time.perf_counter() - t0)
            if res.x is None or ref is None:
                diff = math.inf
            else:
                diff = max(diff, float(np.max(np.abs(res.x - ref))))
        out[name] = {**pct(times), "max_abs_diff": diff}
    return out


def measure(frames: list[SensorFrame], est: Estimator, ctrl: IdClfQp, floor: RawFloor,
            terms: DeviceModel, rate: float) -> dict[str, Any]:
    """Capture pass (warm-up, problems), then the measured pass, interleaved per state."""
    dt_s = 1.0 / rate
    known = {"ankle": 10.0}
    states, qps, generic = [], [], []
    failures = 0
    est.reset()
    ctrl.activate(est.update(frames[0]))
    applied: dict[str, float] = {}  # the torque written last tick: the QP's slew window
    for frame in frames:
        state = est.update(frame)
        out = ctrl.update(ControlInputs(frame.t_s, dt_s, state, frame, known, applied))
        applied = written(out, applied)
        failures += not out.ok
        states.append(state)
        qps.append(capture_problem(ctrl))
        generic.append(generic_problem(ctrl))
    # the captured problems are set-up data too: frozen with the rest, so the collector does
    # not walk thousands of them inside the measured pass (the loop holds no such lists)
    gc.collect()
    gc.freeze()
    n = len(frames)
    full, flo, t_est, t_solve, t_terms, t_rest, cpu = (np.zeros(n) for _ in range(7))
    again = np.zeros(n)
    collections = [0, 0, 0]

    def count_gc(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            collections[info["generation"]] += 1

    gc.callbacks.append(count_gc)
    ru0 = resource.getrusage(resource.RUSAGE_THREAD)
    est.reset()
    ctrl.activate(est.update(frames[0]))
    pc = time.perf_counter
    tt = time.thread_time_ns
    applied = {}
    steal0 = read_steal()
    w0 = pc()
    for i, frame in enumerate(frames):
        c0 = tt()  # the thread's CPU time, outside the wall-clock pair (its read is a syscall)
        t0 = pc()
        state = est.update(frame)
        t1 = pc()
        out = ctrl.update(ControlInputs(frame.t_s, dt_s, state, frame, known, applied))
        t2 = pc()
        cpu[i] = (tt() - c0) * 1e-9
        applied = written(out, applied)
        st = states[i]
        floor.prepare(qps[i])
        t3 = pc()
        floor.run(st.q, st.qd, qps[i])
        t4 = pc()
        terms.compute(st.q, st.qd)
        t5 = pc()
        full[i], flo[i], t_est[i], t_terms[i] = t2 - t0, t4 - t3, t1 - t0, t5 - t4
        t_solve[i] = out.solve_time_s
        t_rest[i] = (t2 - t1) - out.solve_time_s - (t5 - t4)
    ru1 = resource.getrusage(resource.RUSAGE_THREAD)
    wall = pc() - w0
    steal1 = read_steal()
    # a second pass over the same states: a tick slow in both is slow by its own work (a
    # code path), one slow in one pass only was hit by something outside it
    est.reset()
    ctrl.activate(est.update(frames[0]))
    applied = {}
    for i, frame in enumerate(frames):
        t0 = pc()
        state = est.update(frame)
        out = ctrl.update(ControlInputs(frame.t_s, dt_s, state, frame, known, applied))
        again[i] = pc() - t0
        applied = written(out, applied)
    gc.callbacks.remove(count_gc)
    counters = {"gc_collections": collections,
                "minor_page_faults": ru1.ru_minflt - ru0.ru_minflt,
                "major_page_faults": ru1.ru_majflt - ru0.ru_majflt,
                "voluntary_switches": ru1.ru_nvcsw - ru0.ru_nvcsw,
                "involuntary_switches": ru1.ru_nivcsw - ru0.ru_nivcsw}
    return {"full": full, "floor": flo, "estimator": t_est, "model_terms": t_terms,
            "solve": t_solve, "assembly_and_overhead": t_rest, "failures": failures,
            "generic": generic, "again": again, "counters": counters, "thread_cpu": cpu,
            "steal": steal_summary(steal0, steal1, wall)}


def read_steal() -> dict[str, int] | None:
    """The ``steal`` column of /proc/stat (USER_HZ ticks) for all CPUs and each CPU; None
    where the file or the column is missing."""
    try:
        lines = Path("/proc/stat").read_text().splitlines()
    except OSError:
        return None
    out: dict[str, int] = {}
    for line in lines:
        parts = line.split()
        if parts and parts[0].startswith("cpu") and len(parts) > 8:
            out[parts[0]] = int(parts[8])
    return out or None


def steal_summary(before: dict[str, int] | None, after: dict[str, int] | None,
                  wall_s: float) -> dict[str, Any]:
    """Steal over the measured pass: ticks per CPU and the share of the pass's wall time
    (a guest whose host does not account steal reports 0: then the stalls are not seen here,
    only in the per-update wall minus CPU time and in the stall probe)."""
    if before is None or after is None:
        return {"available": False}
    hz = os.sysconf("SC_CLK_TCK")
    ticks = {k: after[k] - before[k] for k in after if k in before}
    n_cpu = max(1, len(ticks) - 1)
    return {"available": True, "ticks": ticks, "user_hz": hz, "wall_s": round(wall_s, 3),
            "share_all_cpus": round(ticks.get("cpu", 0) / hz / (wall_s * n_cpu), 4) if wall_s > 0 else 0.0}


def stall_probe(seconds: float = 0.5, gap_s: float = 20e-6) -> dict[str, float]:
    """The machine's own stalls in the same run, priority and CPU: a loop that only reads the
    clock (one read ~0.2 us) and counts the gaps >= ``gap_s`` between reads. Gaps that come
    as a Poisson stream of rate ``rate`` hit a tick of length d with probability
    1 - exp(-rate d): the share of ticks a p99 cannot avoid on this machine whatever the code."""
    pc = time.perf_counter
    gaps: list[float] = [0.0] * 100_000
    k = 0
    t_end = pc() + seconds
    prev = t0 = pc()
    while prev < t_end:
        t = pc()
        if t - prev >= gap_s and k < len(gaps):
            gaps[k] = t - prev
            k += 1
        prev = t
    span = prev - t0
    g = np.asarray(gaps[:k]) * 1e6
    return {"gaps_per_s": round(k / span, 1), "stalled_fraction": round(float(g.sum()) * 1e-6 / span, 4),
            "gap_p50_us": round(float(np.percentile(g, 50)), 1) if k else 0.0,
            "gap_max_us": round(float(g.max()), 1) if k else 0.0}


def profile(frames: list[SensorFrame], est: Estimator, ctrl: IdClfQp, rate: float,
            passes: int = 5, top: int = 14) -> dict[str, Any]:
    """Top entries by own time and by cumulative time, per tick: each the minimum over
    ``passes`` profiled passes, so a preemption inside one pass does not rank a function."""
    import cProfile
    import pstats

    known = {"ankle": 10.0}
    n = len(frames)
    best: dict[str, dict[str, float]] = {}
    for _ in range(passes):
        est.reset()
        ctrl.activate(est.update(frames[0]))
        prof = cProfile.Profile()
        prof.enable()
        applied: dict[str, float] = {}
        for frame in frames:
            state = est.update(frame)
            out = ctrl.update(ControlInputs(frame.t_s, 1.0 / rate, state, frame, known, applied))
            applied = written(out, applied)
        prof.disable()
        stats: dict[Any, Any] = pstats.Stats(prof).stats  # type: ignore[attr-defined]
        for (path, line, name), (_, calls, own, cum, _) in stats.items():
            short = path.split(str(ROOT) + "/")[-1] if path.startswith(str(ROOT)) else Path(path).name
            key = f"{short}:{line}({name})"
            row = {"calls_per_tick": round(calls / n, 2), "own_us": own / n * 1e6, "cumulative_us": cum / n * 1e6}
            if key in best:
                row["own_us"] = min(row["own_us"], best[key]["own_us"])
                row["cumulative_us"] = min(row["cumulative_us"], best[key]["cumulative_us"])
            best[key] = row
    rows: list[dict[str, Any]] = [
            {"function": k, "calls_per_tick": v["calls_per_tick"], "own_us": round(v["own_us"], 2),
             "cumulative_us": round(v["cumulative_us"], 2)} for k, v in best.items()]
    return {"passes": passes,
            "top_tottime": sorted(rows, key=lambda r: -r["own_us"])[:top],
            "top_cumtime": sorted(rows, key=lambda r: -r["cumulative_us"])[:top]}


def friction_cost(ctrl: IdClfQp, frames: list[SensorFrame], est: Estimator) -> dict[str, float]:
    """The option's own per-tick work (``_add_friction``: the friction into H), timed alone on
    the run's states; its share of the update is the difference of two runs with and without."""
    est.reset()
    assert ctrl.model is not None
    model, times = ctrl.model, []
    for frame in frames:
        state = est.update(frame)
        inputs = ControlInputs(frame.t_s, 0.006, state, frame, {"ankle": 10.0}, {"knee": 5.0})
        t0 = time.perf_counter()
        ctrl._add_friction(inputs, model)
        times.append(time.perf_counter() - t0)
    return pct(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--strides", type=int, default=30, help="30 strides at 166 Hz: ~5500 updates")
    parser.add_argument("--rate", type=float, default=166.0)
    parser.add_argument("--priority", type=int, default=None, help="SCHED_FIFO priority (1-99)")
    parser.add_argument("--cpu", type=int, default=None, help="pin to this CPU")
    parser.add_argument("--quick", action="store_true", help="a few seconds: 3 strides")
    parser.add_argument("--profile", action="store_true", help="add a cProfile pass (top entries)")
    parser.add_argument("--numpy", action="store_true", help="without the compiled tick and insole scan")
    parser.add_argument("--friction-model", choices=("none", "device"), default="none",
                        help="the QP's friction option (docs/decisions/control.md, 'Friction in the QP's model')")
    parser.add_argument("--position-barrier", action="store_true",
                        help="the knee QP's soft-range barrier (docs/decisions/control.md, 'Soft-range barrier "
                        "on the knee QP'; it runs the numpy path)")
    parser.add_argument("--floor", choices=("c", "python"), default="c",
                        help="the floor's daqp call: the C entry point (default) or daqp.solve")
    args = parser.parse_args()
    if args.quick:
        args.strides = min(args.strides, 3)
    load_start = os.getloadavg()[0]
    device = load_data_file("devices", "ampro3", DeviceSpec, ROOT / "configs")
    subject = load_data_file("subjects", "subject1", SubjectSpec, ROOT / "configs")
    frames = synthetic_frames(device, subject, args.rate, args.strides)
    est = Estimator(device, str(GAIT), args.rate, EstimationConfig())
    params: dict[str, Any] = {}
    if args.numpy:
        params["kernel"] = False
        est.insole.compiled = False
        if hasattr(est, "compiled"):  # the estimator's compiled tick (third step)
            est.compiled = False
    params["friction_model"] = args.friction_model
    if args.position_barrier:
        params["position_barrier"] = True
    ctrl = IdClfQp.from_params(params, "knee")
    assert isinstance(ctrl, IdClfQp)
    # the run's limits (the safety layer's defaults), as the loop passes them
    limits = joint_limits(SafetyConfig(), device, ("knee", "ankle"), args.rate)
    ctrl.configure(ControllerContext("knee", args.rate, device, subject, str(GAIT), limits=limits))
    terms = DeviceModel(device, include_armature=True)
    floor = RawFloor(terms, args.floor)
    gc.collect()
    gc.freeze()  # as the loop does after set-up (REFERENCE_DATA section 7)
    rt = apply_realtime_settings(RealtimeSettings(
        priority=args.priority, cpu_affinity=None if args.cpu is None else [args.cpu]))
    try:
        r = measure(frames, est, ctrl, floor, terms, args.rate)
        stalls = stall_probe()
    finally:
        if args.priority is not None:  # back to normal before the (slow) backend comparison
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    full_p, floor_p = pct(r["full"]), pct(r["floor"])
    backends = compare_backends(r["generic"])
    ratio_p50, ratio_p99 = full_p["p50"] / floor_p["p50"], full_p["p99"] / floor_p["p99"]
    print(json.dumps({
        "bench": "controller_tick", "quick": args.quick,
        "controller_update_us": full_p,
        "floor_us": floor_p,
        "floor_solver": floor.solver,
        # the thread's CPU time per update (estimator + update, measured around the wall pair):
        # what the code costs the CPU, with the host's and the guest's stalls only where the
        # guest charges them to the running thread; the target is the wall time above
        "controller_update_thread_cpu_us": pct(r["thread_cpu"]),
        "steal_during_measured_pass": r["steal"],
        "compiled": {"tick": bool(getattr(ctrl, "_fused", False)),
                     "output_in_tick": bool(getattr(ctrl, "_fused_output", False)),
                     "estimator_tick": bool(getattr(est, "compiled", False)),
                     "insole_scan": bool(getattr(est.insole, "compiled", False))},
        "ratio_p99": round(ratio_p99, 2),
        "ratio_p50": round(ratio_p50, 2),
        "breakdown_us": {k: pct(r[k]) for k in ("estimator", "model_terms", "assembly_and_overhead",
                                                 "solve")},
        "p99_diagnosis": {
            **r["counters"],
            "update_second_pass_us": pct(r["again"]),
            # the per-tick minimum of the two passes: what the code itself costs at p99
            "update_min_of_two_passes_us": pct(np.minimum(r["full"], r["again"])),
            "machine_stalls_ge_20us": stalls,
            "share_of_updates_a_stall_hits": round(
                1.0 - math.exp(-stalls["gaps_per_s"] * full_p["p50"] * 1e-6), 4),
        },
        "backends": backends,
        "friction_model": args.friction_model,
        "position_barrier": {"on": args.position_barrier, "ticks": ctrl.barrier_ticks, "active": ctrl.barrier_active,
                             "relaxed": ctrl.barrier_relaxed} if args.position_barrier else {"on": False},
        **({"friction_term_us": friction_cost(ctrl, frames, est)} if ctrl.friction is not None else {}),
        "reference": "quadprog",
        "ticks": len(frames),
        "failed_updates": r["failures"],
        "rate_hz": args.rate,
        "target": {"p99_us": TARGET_P99_US, "ratio": TARGET_RATIO,
                   "met": full_p["p99"] <= TARGET_P99_US and max(ratio_p50, ratio_p99) <= TARGET_RATIO},
        "load_average_1min": [round(load_start, 2), round(os.getloadavg()[0], 2)],
        "realtime": {"applied": list(rt.applied), "not_applied": list(rt.not_applied)},
        "cpus": os.cpu_count(),
        **({"profile": profile(frames, est, ctrl, args.rate)} if args.profile else {}),
    }))


if __name__ == "__main__":
    main()
