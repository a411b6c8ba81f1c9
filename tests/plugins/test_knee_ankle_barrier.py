"""knee_ankle_id_clf_qp plans within the soft joint range: the exponential control barrier
rows on qdd, their gains from the written criterion, the slack's reporting, and the retry of
a problem daqp's equality reduction refuses (docs/decisions/knee-ankle.md, "Third session")."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from framework.config.device import DeviceSpec
from framework.config.loader import load_data_file
from framework.config.models import SafetyConfig
from framework.config.subject import SubjectSpec
from framework.controller import ControlInputs, ControllerContext
from framework.gait import Gait
from framework.insole import insole_layout
from framework.limits import joint_limits
from framework.model import ANKLE_INDEX, KNEE_INDEX, NQ, DeviceModel
from framework.signals import Domain, EstimatedState, InsoleFrame, QpStatus, SampleMeta, SensorFrame
from plugins.knee_ankle_id_clf_qp import (
    SLACK,
    JointBarrier,
    KneeAnkleIdClfQp,
    KneeAnkleIdClfQpConfig,
    daqp_without_reduction,
)
from plugins.qp_backends import INF, DaqpNative

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
GAIT = str(CONFIGS / "gaits" / "normative.yaml")
DATA = Path(__file__).resolve().parent / "data"
RATE_HZ = 166.0
DT = 1.0 / RATE_HZ


def make(device: DeviceSpec, safety: SafetyConfig | None = None, **params: object) -> KneeAnkleIdClfQp:
    """The controller as the manager configures it: the safety layer's limits in the context."""
    ctrl = KneeAnkleIdClfQp(KneeAnkleIdClfQpConfig.model_validate({"epsilon": 0.025, **params}), "ankle")
    subject = load_data_file("subjects", "subject1", SubjectSpec, CONFIGS)
    limits = joint_limits(safety or SafetyConfig(), device, ("knee", "ankle"), RATE_HZ)
    ctrl.configure(ControllerContext("ankle", RATE_HZ, device, subject, GAIT, limits=limits))
    return ctrl


def swing(q_knee: float, q_ankle: float, qd_knee: float, qd_ankle: float, tau: float = 0.4,
          t_s: float = 0.0) -> EstimatedState:
    q = np.array([0.3, 0.9, -0.2, q_knee, q_ankle])
    qd = np.array([0.8, 0.0, 0.0, qd_knee, qd_ankle])
    return EstimatedState(t_s, q, qd, Domain.NON_STANCE, tau, np.array([0.0, -60.0, 0.0]),
                          np.array([math.nan, 0.0, 0.0]), False)


def inputs(state: EstimatedState, device: DeviceSpec, applied: dict[str, float] | None = None) -> ControlInputs:
    """A swing tick: an unloaded insole map, the torques written last tick (``applied``)."""
    cells = np.zeros(insole_layout(device.foot.insole).n_cells)
    insole = InsoleFrame(cells, 0.0, 0.0, 0.0, 0.0, SampleMeta(state.t_s, state.t_s, 0))
    return ControlInputs(state.t_s, DT, state, SensorFrame(state.t_s, {}, None, insole, None), {}, applied or {})


def gait_speed(gait: Gait, joint: str) -> float:
    """The gait's top desired joint speed by finite differences of the curves' values."""
    ph = gait.phase
    top = 0.0
    for domain, duration in ((Domain.STANCE, ph.stance_duration_s), (Domain.NON_STANCE, ph.non_stance_duration_s)):
        tau = np.linspace(0.0, 1.0, 20001)
        value = np.array([gait.curve(domain, joint).value(float(t)) for t in tau])
        top = max(top, float(np.max(np.abs(np.diff(value)))) / (tau[1] * duration))
    return top


# ------------------------------------------------------------------ gains and range

@pytest.mark.parametrize("order", [2, 3])
def test_gains_and_range_come_from_the_limits_the_model_and_the_gait(device: DeviceSpec, gait: Gait,
                                                                     order: int) -> None:
    """The soft range is the safety layer's (another margin, another range), the bandwidth the
    criterion's w = sqrt(rate / (c I v)) (c = 1 at order 2, 3 at order 3) from the limits'
    slew, the model's inertia at q = 0 and the gait's top speed; poles all at -w."""
    safety = SafetyConfig(joint_limit_margin_rad=0.05, torque_rise_time_s=0.08)
    ctrl = make(device, safety, barrier_order=order)
    limits = joint_limits(safety, device, ("knee", "ankle"), RATE_HZ)
    model = DeviceModel(device, include_armature=True)
    model.compute(np.zeros(NQ), np.zeros(NQ))
    assert ctrl.barriers is not None
    omegas = []
    for barrier, joint, idx in zip(ctrl.barriers, ("knee", "ankle"), (KNEE_INDEX, ANKLE_INDEX), strict=True):
        lim = limits[joint]
        assert (barrier.q_min, barrier.q_max) == (lim.position_min_rad, lim.position_max_rad)
        spec = getattr(device.joints, joint)
        assert barrier.q_min == pytest.approx(spec.position_min_rad + 0.05)
        c = 1.0 if order == 2 else 3.0
        omega = math.sqrt(lim.rate_nm_s / (c * model.D[idx, idx] * gait_speed(gait, joint)))
        assert barrier.omega == pytest.approx(omega, rel=1e-4)
        # the characteristic polynomial's roots are all -w (critically damped / triple pole)
        coeffs = [1.0, barrier.k1, barrier.k0] if order == 2 else [1.0, barrier.k2, barrier.k1, barrier.k0]
        np.testing.assert_allclose(np.roots(coeffs).real, -omega, rtol=1e-3)
        omegas.append(barrier.omega)
    # AMPRO3, normative gait, default safety: the numbers of the decision record
    default = make(device, barrier_order=order)
    assert default.barriers is not None
    expect = (28.3, 37.5) if order == 2 else (16.3, 21.6)
    assert [round(b.omega, 1) for b in default.barriers] == list(expect)
    assert omegas[0] < expect[0]  # the slower slew (80 ms rise) gives a slower barrier


def test_no_limits_in_the_context_means_no_barrier_rows(device: DeviceSpec) -> None:
    ctrl = KneeAnkleIdClfQp(KneeAnkleIdClfQpConfig(epsilon=0.025), "ankle")
    subject = load_data_file("subjects", "subject1", SubjectSpec, CONFIGS)
    ctrl.configure(ControllerContext("ankle", RATE_HZ, device, subject, GAIT))
    assert ctrl.barriers is None
    assert make(device, position_barrier=False).barriers is None
    out = ctrl.update(inputs(swing(0.5, 0.0, 0.0, 0.0), device))
    assert out.ok and ctrl.barrier_ticks == 0
    assert ctrl.last_x is not None and np.all(ctrl.last_x[SLACK] == 0.0)


def test_barrier_parameters_are_checked() -> None:
    with pytest.raises(ValueError, match="soft range"):
        JointBarrier(0.3, 0.3, 1000.0, 0.5, 4.0)
    with pytest.raises(ValueError, match="gait speed"):
        JointBarrier(-0.4, 0.3, 1000.0, 0.5, 0.0)
    with pytest.raises(ValueError, match="order"):
        JointBarrier(-0.4, 0.3, 1000.0, 0.5, 4.0, order=4)


# ------------------------------------------------------------------ rows against the model

def _rollout(device: DeviceSpec, gait: Gait, safety: SafetyConfig, tau0: float, duration_s: float,
             **params: object) -> tuple[KneeAnkleIdClfQp, np.ndarray]:
    """Closed loop under the model from the gait's swing state at ``tau0``: each tick the QP's
    torques (within the slew window of the torques it wrote the tick before) and the qdd the
    model gives them with the measured socket wrench, integrated over the tick; the phase
    runs at the gait's swing duration. Returns the controller and the joint angles per tick."""
    ctrl = make(device, safety, **params)
    assert ctrl.model is not None
    model = ctrl.model
    dur = gait.phase.non_stance_duration_s
    k, a = (gait.curve(Domain.NON_STANCE, j).evaluate(tau0) for j in ("knee", "ankle"))
    start = swing(k[0], a[0], k[1] / dur, a[1] / dur, tau=tau0)
    ctrl.activate(start)
    q, qd = start.q.copy(), start.qd.copy()
    applied: dict[str, float] = {}
    angles = []
    for i in range(int(duration_s / DT)):
        now = EstimatedState(i * DT, q.copy(), qd.copy(), Domain.NON_STANCE, min(1.0, tau0 + i * DT / dur),
                             start.socket_wrench, start.ground, False)
        out = ctrl.update(inputs(now, device, applied))
        assert out.ok, out.reason
        applied = dict(out.torque_nm)
        u = np.array([applied["knee"], applied["ankle"]])
        model.compute(q, qd)
        qdd = np.linalg.solve(model.D, model.B @ u + model.J_f.T @ start.socket_wrench - model.H)
        q = q + qd * DT + 0.5 * qdd * DT * DT
        qd = qd + qdd * DT
        angles.append(q[[KNEE_INDEX, ANKLE_INDEX]].copy())
    return ctrl, np.array(angles)


@pytest.mark.parametrize("order", [2, 3])
def test_a_range_the_gait_leaves_is_kept_under_the_model(device: DeviceSpec, gait: Gait, order: int) -> None:
    """A soft range that cuts into the gait (a 0.25 rad guard margin: the knee's soft minimum
    0.20 rad, above the swing's terminal 0.04): tracking alone drives the knee through it in
    terminal swing; with the barrier rows the same closed loop under the model stays inside
    on both joints (order 2 without using its slack)."""
    safety = SafetyConfig(joint_limit_margin_rad=0.25)
    limits = joint_limits(safety, device, ("knee", "ankle"), RATE_HZ)
    kmin = limits["knee"].position_min_rad
    amin, amax = limits["ankle"].position_min_rad, limits["ankle"].position_max_rad
    barred, angles = _rollout(device, gait, safety, 0.55, 0.29, barrier_order=order)
    free, angles_free = _rollout(device, gait, safety, 0.55, 0.29, position_barrier=False)
    assert (angles_free[:, 0] - kmin).min() < -0.1  # the premise: without the rows it passes
    assert free.barrier_ticks == 0
    assert (angles[:, 0] - kmin).min() >= 0.0
    assert (angles[:, 1] - amin).min() >= 0.0 and (amax - angles[:, 1]).min() >= 0.0
    assert barred.barrier_active[0] >= 10  # the knee's row bound over terminal swing
    if order == 2:
        assert int(barred.barrier_relaxed.sum()) == 0


def test_each_tick_the_plan_satisfies_the_rows(device: DeviceSpec) -> None:
    """The QP's qdd meets hdd + k1 hd + k0 h >= 0 (order 2) on every bound, up to the slack."""
    ctrl = make(device, barrier_order=2)
    assert ctrl.barriers is not None
    rng = np.random.default_rng(4)
    binding = 0
    for _ in range(40):
        b_k, b_a = ctrl.barriers
        state = swing(rng.uniform(b_k.q_min, b_k.q_min + 0.1), rng.uniform(b_a.q_max - 0.05, b_a.q_max),
                      rng.uniform(-8.0, -2.0), rng.uniform(2.0, 8.0), tau=float(rng.uniform(0.1, 0.9)))
        ctrl.activate(state)
        assert ctrl.update(inputs(state, device)).ok
        x = ctrl.last_x
        assert x is not None and ctrl.last_barrier is not None
        for j, (barrier, idx) in enumerate(zip(ctrl.barriers, (KNEE_INDEX, ANKLE_INDEX), strict=True)):
            q, qd, qdd = float(state.q[idx]), float(state.qd[idx]), float(x[idx])
            s = float(x[SLACK][j])
            low = qdd + barrier.k1 * qd + barrier.k0 * (q - barrier.q_min)
            high = -qdd - barrier.k1 * qd + barrier.k0 * (barrier.q_max - q)
            assert low >= -s - 1e-6 and high >= -s - 1e-6
            binding += ctrl.last_barrier[0][j]
    assert binding >= 10  # the draw does reach the bounds


# ------------------------------------------------------------------ slack reporting

def test_a_joint_the_window_cannot_stop_is_reported_relaxed(device: DeviceSpec) -> None:
    """Ankle 0.01 rad below its maximum at 10 rad/s toward it, its last torque +100 N m: the
    slew window (+-16.9 N m) leaves no qdd that keeps the barrier, so its slack is used and the
    tick is counted relaxed; the torque is the window's edge toward the bound's side."""
    ctrl = make(device)
    assert ctrl.barriers is not None
    amax = ctrl.barriers[1].q_max
    state = swing(0.6, amax - 0.01, 0.0, 10.0)
    out = ctrl.update(inputs(state, device, {"knee": 0.0, "ankle": 100.0}))
    assert out.ok
    assert ctrl.last_barrier is not None
    active, relaxed, slack = ctrl.last_barrier
    assert active[1] and relaxed[1] and slack[1] > ctrl._relax_tol
    assert ctrl.barrier_ticks == 1
    assert ctrl.barrier_relaxed.tolist() == [int(r) for r in relaxed]
    assert ctrl.barrier_active.tolist() == [int(a) for a in active]

    step = ctrl.u_max[1] / 0.05 / RATE_HZ
    assert out.torque_nm["ankle"] == pytest.approx(100.0 - step, abs=1e-6)  # brakes as hard as it may


def test_far_from_the_bounds_the_barrier_changes_nothing(device: DeviceSpec, gait: Gait) -> None:
    """States on the gait's desired trajectory in mid swing, last tick's plan the same: the
    rows do not bind, nothing is relaxed and the torques are those of the QP without rows."""
    rng = np.random.default_rng(8)
    checked = 0
    for tau in np.linspace(0.15, 0.55, 9):
        k, a = (gait.curve(Domain.NON_STANCE, j).evaluate(float(tau)) for j in ("knee", "ankle"))
        dur = gait.phase.non_stance_duration_s
        state = swing(k[0] + rng.normal(0, 0.01), a[0] + rng.normal(0, 0.01), k[1] / dur, a[1] / dur, tau=float(tau))
        free = make(device, position_barrier=False)
        barred = make(device)
        ref = free.update(inputs(state, device))
        assert ref.ok and free.last_x is not None
        barred.x_prev[:] = free.last_x  # last tick planned what the free QP plans now
        out = barred.update(inputs(state, device))
        assert out.ok and barred.last_barrier is not None
        assert barred.last_barrier[0] == (False, False) and barred.last_barrier[1] == (False, False)
        assert barred.barrier_active.tolist() == barred.barrier_relaxed.tolist() == [0, 0]
        for joint in ("knee", "ankle"):
            assert out.torque_nm[joint] == pytest.approx(ref.torque_nm[joint], rel=1e-6, abs=1e-6)
        checked += 1
    assert checked == 9


# ------------------------------------------------------------------ daqp's equality reduction

@pytest.mark.parametrize("case", ["grass", "sidewalk"])
def test_a_problem_the_reduction_refuses_is_solved_without_it(case: str) -> None:
    """Problems captured from the 40 s runs (grass 8.30 s: a touch ending a stance at tau = 0,
    F_z 7 N; sidewalk 11.47 s: a toe-first landing) that daqp with its forced equality reduction
    calls infeasible: daqp without it solves them, and its solution meets every constraint and
    is proxqp's."""
    import qpsolvers

    data = np.load(DATA / "knee_ankle_daqp_refused.npz")
    p = {k: data[f"{case}_{k}"] for k in ("h", "f", "lb", "ub", "a_eq", "b_eq", "a_in", "b_in")}
    n, n_eq, n_in = p["lb"].size, p["b_eq"].size, p["b_in"].size
    backend = DaqpNative(n, n_eq, n_in, False)
    buf = backend.buffers
    for name in ("lb", "ub", "a_eq", "b_eq", "a_in", "b_in"):
        getattr(buf, name)[...] = p[name]
    assert backend.solve_buffers(p["h"], p["f"], None).status == QpStatus.INFEASIBLE  # the premise
    x, iterations = daqp_without_reduction(buf, p["h"], p["f"])
    assert x is not None and iterations > 0
    np.testing.assert_allclose(p["a_eq"] @ x, p["b_eq"], atol=1e-6)
    assert np.all(p["a_in"] @ x <= p["b_in"] + 1e-6)
    assert np.all(x >= p["lb"] - 1e-9) and np.all(x <= p["ub"] + 1e-9)
    lb = np.where(p["lb"] <= -INF, -np.inf, p["lb"])
    ub = np.where(p["ub"] >= INF, np.inf, p["ub"])
    ref = qpsolvers.solve_qp(p["h"], p["f"], p["a_in"], p["b_in"], p["a_eq"], p["b_eq"], lb, ub,
                             solver="proxqp", eps_abs=1e-9)
    assert ref is not None
    np.testing.assert_allclose(x, ref, atol=1e-6 * max(1.0, float(np.max(np.abs(ref)))))
