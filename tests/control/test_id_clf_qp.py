"""ID-CLF-QP family: feedback-linearisation equivalence, dynamics equality, CLF
bound, force-sensing prediction vs forward dynamics, backends, failure path."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from framework.config.device import DeviceSpec
from framework.config.subject import SubjectSpec
from framework.controller import ControlInputs, ControllerContext
from framework.gait import Gait, load_gait
from framework.model import DeviceModel
from framework.signals import EstimatedState, QpStatus, SensorFrame
from plugins.id_clf_qp import LAM, IdClfQp, IdClfQpForceEstimate, IdClfQpNoSensor, U
from tests.control.states import stance_state, swing_state

ROOT = Path(__file__).resolve().parents[2]
GAIT = str(ROOT / "tests/control/gait_unscaled.yaml")  # the gait these tests were calibrated on
SUBJECT = SubjectSpec(name="s", height_m=1.7, mass_kg=62.0)


@pytest.fixture(scope="module")
def gait() -> Gait:
    return load_gait(GAIT)


def make(cls: type[IdClfQp], device: DeviceSpec, loose: bool = True, **params: Any) -> IdClfQp:
    ctrl = cls.from_params(params, "knee")
    assert isinstance(ctrl, IdClfQp)
    ctrl.configure(ControllerContext("knee", 166.0, device, SUBJECT, GAIT))
    if loose:
        ctrl.u_max = 1e5
    return ctrl


def inputs(state: EstimatedState, ankle: float = 5.0) -> ControlInputs:
    return ControlInputs(state.t_s, 1 / 166, state, SensorFrame(state.t_s, {}, None, None, None),
                         {"ankle": ankle})


def feedlin_torque(ctrl: IdClfQp, state: EstimatedState, u_ankle: float) -> float:
    """Paper eq. (feedlin) by explicit inversion of the constrained dynamics."""
    m = DeviceModel(ctrl.model.device, include_armature=ctrl.config.include_armature)  # type: ignore[union-attr]
    m.compute(state.q, state.qd)
    sensed = ctrl.force_source == "sensed"
    rows = [0] if sensed else [0, 1, 2]
    jc = m.J_h[rows]
    known = m.J_f.T @ (state.socket_wrench if sensed else np.zeros(3))
    if sensed:
        known = known + m.J_h[1:].T @ state.ground[1:]
    nc = len(rows)
    kkt = np.zeros((5 + nc, 5 + nc))
    kkt[:5, :5] = m.D
    kkt[:5, 5:] = -jc.T
    kkt[5:, :5] = jc
    kinv = np.linalg.inv(kkt)

    def qdd(u: float) -> np.ndarray:
        rhs = np.concatenate([-m.H + m.B @ np.array([u, u_ankle]) + known, -m.Jdot_h_qd[rows]])
        return (kinv @ rhs)[:5]

    y, ydot, _, _, jy, by = ctrl._output(state, m, True)
    nu = -ctrl.kp * y - ctrl.kd * ydot
    q0, q1 = qdd(0.0), qdd(1.0)
    lglf = float(jy @ (q1 - q0))
    lf2 = float(jy @ q0) + by
    return (nu - lf2) / lglf


@pytest.mark.parametrize("cls", [IdClfQp, IdClfQpNoSensor])
@pytest.mark.parametrize("phase_in_jacobian", [True, False])
def test_qp_equals_feedback_linearisation(device: DeviceSpec, gait: Gait, cls: type[IdClfQp],
                                          phase_in_jacobian: bool) -> None:
    rng = np.random.default_rng(11)
    ctrl = make(cls, device, phase_in_jacobian=phase_in_jacobian)
    m = DeviceModel(device)
    worst = 0.0
    for _ in range(25):
        st = stance_state(m, gait, rng.uniform(0.05, 0.95), rng)
        ctrl.activate(st)
        out = ctrl.update(inputs(st))
        assert out.ok and out.qp_status == QpStatus.SOLVED
        assert out.delta == pytest.approx(0.0, abs=1e-9)  # CLF satisfied by nu_pd
        ref = feedlin_torque(ctrl, st, 5.0)
        worst = max(worst, abs(out.torque_nm["knee"] - ref))
        assert out.torque_nm["knee"] == pytest.approx(ref, abs=1e-6)
    assert worst < 1e-6


@pytest.mark.parametrize("cls", [IdClfQp, IdClfQpNoSensor, IdClfQpForceEstimate])
@pytest.mark.parametrize("loose", [True, False])
def test_dynamics_equality_and_clf_bound(device: DeviceSpec, gait: Gait, cls: type[IdClfQp],
                                         loose: bool) -> None:
    rng = np.random.default_rng(5)
    ctrl = make(cls, device, loose=loose, torque_limit_scale=0.1)
    m = DeviceModel(device, include_armature=True)
    binding = 0
    for i in range(40):
        tau = rng.uniform(0.05, 0.95)
        st = stance_state(m, gait, tau, rng, noise=0.2) if i % 2 else swing_state(gait, tau, rng, 0.3)
        out = ctrl.update(inputs(st))
        assert out.ok, out.reason
        x = ctrl.last_x
        assert x is not None
        m.compute(st.q, st.qd)
        jc = m.J_h
        resid = (m.D @ x[:5] + m.H - m.B @ np.array([x[U], 5.0]) - jc.T @ x[LAM]
                 - m.J_f.T @ ctrl.last_ff)
        assert np.max(np.abs(resid)) < 1e-8
        assert out.clf_vdot <= out.clf_bound + out.delta + 1e-6 * max(1.0, abs(out.clf_bound))
        assert abs(out.torque_nm["knee"]) <= ctrl.u_max + 1e-9
        binding += out.delta > 1e-6
    if not loose:
        assert binding > 0  # the tight torque box makes the CLF row bind somewhere


def _rigid_plant(m: DeviceModel, st: EstimatedState, u: np.ndarray, ff: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m.compute(st.q, st.qd)
    kkt = np.zeros((8, 8))
    kkt[:5, :5] = m.D
    kkt[:5, 5:] = -m.J_h.T
    kkt[5:, :5] = m.J_h
    rhs = np.concatenate([m.B @ u + m.J_f.T @ ff - m.H, -m.Jdot_h_qd])
    sol = np.linalg.solve(kkt, rhs)
    return sol[:5], sol[5:]


def test_force_sensing_prediction_matches_forward_dynamics(device: DeviceSpec, gait: Gait) -> None:
    rng = np.random.default_rng(21)
    plant = DeviceModel(device, include_armature=True)
    sensing = make(IdClfQp, device)
    blind = make(IdClfQpNoSensor, device)
    gaps_sensing, gaps_blind = [], []
    for _ in range(10):
        st0 = stance_state(plant, gait, rng.uniform(0.1, 0.9), rng)
        ff = st0.socket_wrench
        ground = np.array([0.0, 600.0, 0.0])
        u = 0.0
        for _ in range(60):  # fixed point: measured forces = the rigid plant's forces under u
            st = EstimatedState(0.0, st0.q, st0.qd, st0.domain, st0.phase, ff,
                                np.array([np.nan, ground[1], ground[2]]), True)
            out = sensing.update(inputs(st))
            u = out.torque_nm["knee"]
            _, ground = _rigid_plant(plant, st, np.array([u, 5.0]), ff)
        qdd_true, _ = _rigid_plant(plant, st, np.array([u, 5.0]), ff)
        assert sensing.last_x is not None
        gaps_sensing.append(np.max(np.abs(sensing.last_x[:5] - qdd_true)))
        out_b = blind.update(inputs(st))
        assert blind.last_x is not None
        qdd_true_b, _ = _rigid_plant(plant, st, np.array([out_b.torque_nm["knee"], 5.0]), ff)
        gaps_blind.append(np.max(np.abs(blind.last_x[:5] - qdd_true_b)))
    assert max(gaps_sensing) < 1e-6
    # the no-sensor model ignores hundreds of newtons at the socket: its prediction is far off
    assert min(gaps_blind) > 10.0, f"no-sensor gap {min(gaps_blind):.1f} rad/s^2 or m/s^2"
    print(f"max |qdd_pred - qdd_true|: sensing {max(gaps_sensing):.2e}, no-sensor {np.median(gaps_blind):.1f} (median)")


def test_backends_agree_including_saturation(device: DeviceSpec, gait: Gait) -> None:
    import qpsolvers
    names = ["daqp_native"] + [n for n in ("daqp", "quadprog", "proxqp") if n in qpsolvers.available_solvers]
    rng = np.random.default_rng(8)
    m = DeviceModel(device)
    states = [stance_state(m, gait, rng.uniform(0.05, 0.95), rng, noise=0.3) for _ in range(15)]
    results: dict[str, list[float]] = {}
    for name in names:
        ctrl = make(IdClfQp, device, loose=False, backend=name, torque_limit_scale=0.1)
        results[name] = []
        for st in states:
            ctrl.activate(st)
            out = ctrl.update(inputs(st))
            assert out.ok, (name, out.reason)
            assert ctrl.last_x is not None and np.all(np.abs(ctrl.last_x[:5]) < 1e5)
            results[name].append(out.torque_nm["knee"])
    ref = np.array(results["daqp_native"])
    assert np.sum(np.abs(ref) > 0.999 * 0.1 * device.joints.knee.torque_limit_nm) >= 2  # saturating cases
    for name in names[1:]:
        np.testing.assert_allclose(results[name], ref, atol=1e-6, err_msg=name)


def test_failed_solve_gives_no_torque(device: DeviceSpec, gait: Gait) -> None:
    rng = np.random.default_rng(2)
    ctrl = make(IdClfQp, device)
    st = stance_state(DeviceModel(device), gait, 0.5, rng)
    ctrl.u_max = -1.0  # empty torque box: the solver must report infeasibility
    out = ctrl.update(inputs(st))
    assert not out.ok
    assert out.qp_status in (QpStatus.INFEASIBLE, QpStatus.FAILED)
    assert np.isnan(out.torque_nm["knee"])
    missing = EstimatedState(0.0, st.q, st.qd, st.domain, st.phase, np.full(3, np.nan), st.ground, True)
    ctrl.u_max = 100.0
    out = ctrl.update(inputs(missing))
    assert not out.ok and "forces" in out.reason and np.isnan(out.torque_nm["knee"])


def test_force_estimate_explains_the_measured_motion(device: DeviceSpec, gait: Gait) -> None:
    # A leg held still in the air (qd constant at zero, no IMU: base acceleration from qd): the observer converges
    # to the static socket wrench, which carries the weight of the leg.
    ctrl = make(IdClfQpForceEstimate, device, force_window=30)
    st = swing_state(gait, 0.5, np.random.default_rng(4))
    st = EstimatedState(0.0, st.q, np.zeros(5), st.domain, st.phase, st.socket_wrench, st.ground, False)
    ctrl.activate(st)
    ctrl.update(inputs(st))
    first = ctrl.last_ff.copy()
    for _ in range(10):
        ctrl.update(inputs(st))
    partial = ctrl.last_ff.copy()
    for _ in range(40):
        ctrl.update(inputs(st))
    plant = DeviceModel(device, include_armature=True)
    plant.compute(st.q, st.qd)
    np.testing.assert_allclose(first, plant.H[:3], atol=1e-9)  # first sample: no averaging lag
    np.testing.assert_allclose(ctrl.last_ff, plant.H[:3], atol=1e-9)
    np.testing.assert_allclose(partial, plant.H[:3], atol=1e-9)
    # it carries the leg's weight: F_f,z about +m g
    assert ctrl.last_ff[1] == pytest.approx(device.total_mass_kg * 9.81, rel=0.05)
    assert len(ctrl.force_estimator.average._buf) == 30  # type: ignore[union-attr]


def test_clf_as_cost_mode_tracks_like_constraint_mode(device: DeviceSpec, gait: Gait) -> None:
    rng = np.random.default_rng(9)
    m = DeviceModel(device)
    a, b = make(IdClfQp, device), make(IdClfQp, device, clf_mode="cost", w_clf_cost=0.0)
    for _ in range(5):
        st = stance_state(m, gait, rng.uniform(0.1, 0.9), rng)
        ta, tb = a.update(inputs(st)).torque_nm["knee"], b.update(inputs(st)).torque_nm["knee"]
        assert ta == pytest.approx(tb, abs=1e-5)
