"""The ID-CLF-QPs' optional friction model (``friction_model: device``, docs/decisions/
control.md "Friction in the QP's model"): its numbers from the device file, the term in the
dynamics rows (and nowhere else), the load loss at the torque written last tick, the compiled
paths reading it as the numpy path does, the option off leaving the QP as it was, and the
force observer counting the friction once."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from framework.config.device import DeviceSpec
from framework.controller import ControlInputs
from framework.estimation import FLAT_FOOT_RAD, SocketWrenchObserver
from framework.gait import Gait
from framework.model import ANKLE_INDEX, KNEE_INDEX, NQ, DeviceModel, JointFriction
from framework.signals import Domain, EstimatedState, SensorFrame
from plugins.id_clf_qp import IdClfQp, IdClfQpForceEstimate, IdClfQpNoSensor
from tests.control.knee_qp import make_knee_qp
from tests.plugins.test_id_clf_qp_kernel import _agree, _solver_inputs, _states

ROOT = Path(__file__).resolve().parents[2]
VARIANTS = [IdClfQp, IdClfQpNoSensor, IdClfQpForceEstimate]


def _inputs(st: EstimatedState, ankle: float, applied: float | None) -> ControlInputs:
    return ControlInputs(st.t_s, 1 / 166, st, SensorFrame(st.t_s, {}, None, None, None), {"ankle": ankle},
                         {} if applied is None else {"knee": applied})


def test_parameters_are_the_device_files(device: DeviceSpec) -> None:
    f = JointFriction.from_device(device)
    assert f.coulomb_nm == (1.0, 1.5) and f.viscous_nm_s_rad == (0.3, 0.4)
    assert f.load_loss == pytest.approx((0.2, 0.2), abs=1e-15)
    # one motor count per 1 ms: 2 pi / (8000 x 120) / 1e-3 and 2 pi / (8000 x 175) / 1e-3
    assert f.sign_scale_rad_s == pytest.approx((6.5450e-3, 4.4880e-3), rel=1e-4)
    assert JointFriction.from_device(device, 0.002).sign_scale_rad_s[0] == pytest.approx(3.2725e-3, rel=1e-4)
    with pytest.raises(ValueError, match="velocity_window_s"):
        JointFriction.from_device(device, 0.0)


def test_a_device_file_without_friction_data_is_refused_by_name(device: DeviceSpec) -> None:
    # The schema defaults friction to 0 and efficiency to 0.8 so such a file still loads; the
    # friction model must not silently build on those guesses.
    raw = device.model_dump()
    for joint in ("knee", "ankle"):
        for field in ("coulomb_friction_nm", "viscous_friction_nm_s_rad"):
            del raw["joints"][joint][field]
    del raw["joints"]["ankle"]["efficiency"]
    bare = DeviceSpec.model_validate(raw)
    with pytest.raises(ValueError) as err:
        JointFriction.from_device(bare)
    text = str(err.value)
    for name in ("knee.coulomb_friction_nm", "knee.viscous_friction_nm_s_rad", "ankle.coulomb_friction_nm",
                 "ankle.viscous_friction_nm_s_rad", "ankle.efficiency"):
        assert name in text
    assert "knee.efficiency" not in text  # given in this file
    assert JointFriction.from_device(device).coulomb_nm == (1.0, 1.5)


def test_resistance_values(device: DeviceSpec) -> None:
    f = JointFriction.from_device(device)
    knee, ankle = f.resistance(1.0, -0.5, 10.0, -20.0)
    assert knee == pytest.approx(0.3 + (1.0 + 0.2 * 10.0), rel=1e-12)  # tanh(153) = 1
    assert ankle == pytest.approx(-0.4 * 0.5 - (1.5 + 0.2 * 20.0), rel=1e-12)
    assert f.resistance(0.0, 0.0, 50.0, 50.0) == (0.0, 0.0)  # no motion, no friction (stick: undetermined)
    assert f.resistance(-1.0, 0.5, -10.0, 20.0) == (-knee, -ankle)  # odd in qd, even in u
    vs = f.sign_scale_rad_s[0]
    k, _ = f.resistance(vs, 0.0, 0.0, 0.0)
    assert k == pytest.approx(0.3 * vs + 1.0 * math.tanh(1.0), rel=1e-12)  # inside the boundary layer


def test_off_by_default(device: DeviceSpec, gait: Gait) -> None:
    c = make_knee_qp(IdClfQp, device)
    assert c.config.friction_model == "none" and c.friction is None
    st = _states(device, gait, 2, 3)[1]
    assert c.update(_inputs(st, 2.5, 10.0)).ok
    assert c.last_friction_nm == (0.0, 0.0)


@pytest.mark.parametrize("cls", VARIANTS)
def test_friction_enters_the_dynamics_rows_only(device: DeviceSpec, gait: Gait, cls: type[IdClfQp]) -> None:
    """Numpy path: with the option on, b_eq's knee and ankle entries are the off QP's minus
    the friction torque; every other array the solver reads is the same bits (the observer's
    F_f aside for the estimating variant, whose rows carry it: compared with F_f held)."""
    off = make_knee_qp(cls, device, kernel=False)
    on = make_knee_qp(cls, device, kernel=False, friction_model="device")
    assert on.friction == JointFriction.from_device(device)
    for st in _states(device, gait, 12, 5):
        for c in (off, on):
            c.x_prev[:] = 0.0
            if c.force_estimator is not None:
                c.force_estimator.reset()
        a, b = off.update(_inputs(st, 2.5, 12.0)), on.update(_inputs(st, 2.5, 12.0))
        assert a.ok and b.ok
        fk, fa = on.last_friction_nm
        expect = on.friction.resistance(float(st.qd[KNEE_INDEX]), float(st.qd[ANKLE_INDEX]), 12.0, 2.5)
        assert (fk, fa) == expect and abs(fk) > 0.3
        if cls is IdClfQpForceEstimate:
            continue  # F_f from the observer differs: it no longer absorbs the friction
        diff = on._b_eq - off._b_eq
        assert diff[KNEE_INDEX] == pytest.approx(-fk, abs=1e-12)
        assert diff[ANKLE_INDEX] == pytest.approx(-fa, abs=1e-12)
        assert np.array_equal(on._b_eq[:KNEE_INDEX], off._b_eq[:KNEE_INDEX])
        assert np.array_equal(on._a_eq, off._a_eq) and np.array_equal(on._h, off._h)
        assert np.array_equal(on._lb, off._lb) and np.array_equal(on._ub, off._ub)


def test_load_loss_at_the_written_torque(device: DeviceSpec, gait: Gait) -> None:
    c = make_knee_qp(IdClfQp, device, friction_model="device")
    st = _states(device, gait, 3, 9)[1]
    qk = float(st.qd[KNEE_INDEX])
    sign = math.tanh(qk / c.friction.sign_scale_rad_s[0])  # type: ignore[union-attr]
    c.update(_inputs(st, 2.5, 0.0))
    at_zero = c.last_friction_nm[0]
    c.update(_inputs(st, 2.5, -30.0))
    assert c.last_friction_nm[0] - at_zero == pytest.approx(0.2 * 30.0 * sign, rel=1e-9)
    # no written torque (a hand-built input): the previous solution's torque stands in
    u_prev = float(c.x_prev[NQ])
    c.update(_inputs(st, 2.5, None))
    assert c.last_friction_nm[0] - at_zero == pytest.approx(0.2 * abs(u_prev) * sign, rel=1e-9)


@pytest.mark.parametrize("kernel", ["ctrl_tick", "qp_tick"])
@pytest.mark.parametrize("cls", VARIANTS)
def test_compiled_paths_agree_with_numpy_with_friction(device: DeviceSpec, gait: Gait, cls: type[IdClfQp],
                                                       kernel: str) -> None:
    """The compiled ticks read the model's H: with the friction in it they give the numpy
    path's bits (outputs and the solver's arrays), as without."""
    new = make_knee_qp(cls, device, friction_model="device")
    old = make_knee_qp(cls, device, friction_model="device", kernel=False)
    assert new._fused and new._fused_output and not old._fused
    if kernel == "qp_tick":
        new._fused_output = False
    torque = 0.0
    for st in _states(device, gait, 45, 17):
        a, b = new.update(_inputs(st, 2.5, torque)), old.update(_inputs(st, 2.5, torque))
        _agree(a, b)
        assert _solver_inputs(new) == _solver_inputs(old)
        assert new.last_friction_nm == old.last_friction_nm
        torque = a.torque_nm["knee"] if a.ok else torque


def _rolled_stance(device: DeviceSpec, model: DeviceModel) -> tuple[np.ndarray, np.ndarray]:
    """A toe-down stance pose (foot pitched past FLAT_FOOT_RAD: the observer's edge row makes
    its six unknowns exact) and a velocity with the knee and ankle moving."""
    q = np.array([0.0, 0.0, 0.1, 0.15, -0.05])
    assert q[2] + q[3] - q[4] > FLAT_FOOT_RAD
    return q, np.array([0.3, -0.1, 0.4, -1.2, 0.8])


def test_observer_counts_friction_once(device: DeviceSpec) -> None:
    """Stance, true dynamics with friction: D qdd + H + tau_f = B u + J_f^T F_f + J_h^T F_g.
    With the friction in the model's H (the controller's option) the observer's F_f is the
    true one; without it the friction is absorbed into F_f (what the option must not then
    model a second time)."""
    model = DeviceModel(device, include_armature=True)
    fric = JointFriction.from_device(device)
    q, qd = _rolled_stance(device, model)
    u = (20.0, -30.0)
    ff_true = np.array([15.0, -600.0, 8.0])
    fx, fz = 40.0, 620.0
    foot = q[2] + q[3] - q[4]
    px = device.foot.toe_x_m
    dx, dz = -px * math.cos(foot), px * math.sin(foot)
    my = dx * fz - dz * fx  # no ground moment about the toe edge (the observer's exact row)
    model.compute(q, qd)
    tau_f = np.zeros(NQ)
    tau_f[KNEE_INDEX], tau_f[ANKLE_INDEX] = fric.resistance(qd[KNEE_INDEX], qd[ANKLE_INDEX], *u)
    rhs = model.B @ np.array(u) + model.J_f.T @ ff_true + model.J_h.T @ np.array([fx, fz, my]) - model.H - tau_f
    qdd = np.linalg.solve(model.D, rhs)
    dt = 1 / 166
    results = []
    for with_friction in (True, False):
        obs = SocketWrenchObserver(device, window=1)
        prev = EstimatedState(0.0, q, qd - qdd * dt, Domain.STANCE, 0.3, np.zeros(3), np.zeros(3), True)
        model.compute(q, prev.qd)
        obs.update(model, prev, u, dt)
        st = EstimatedState(dt, q, qd, Domain.STANCE, 0.3, np.zeros(3), np.zeros(3), True)
        model.compute(q, qd)
        if with_friction:
            fric.add_to(model.H, qd, *u)
        results.append(obs.update(model, st, u, dt).copy())
    counted_once, absorbed = results
    # to the hold rows' pull toward the previous tick's value (HOLD = 1e-3): 0.1 N of 600
    assert np.allclose(counted_once, ff_true, atol=0.1)
    assert np.max(np.abs(absorbed - ff_true)) > 10.0  # the friction (~5-9 N m) went into F_f


def test_knee_ankle_qp_plans_with_the_friction(device: DeviceSpec, gait: Gait) -> None:
    """knee_ankle_id_clf_qp with the option: in swing its plan is the forward dynamics of the
    model with the friction at the previous solution's torques (no torque written: a hand-built
    input), and not that of the frictionless model."""
    from plugins.knee_ankle_id_clf_qp import U as KA_U
    from tests.control.states import swing_state
    from tests.plugins.test_knee_ankle_id_clf_qp import _inputs as ka_inputs
    from tests.plugins.test_knee_ankle_id_clf_qp import make as make_ka

    ctrl = make_ka(device, friction_model="device")
    assert ctrl.friction == JointFriction.from_device(device)
    rng = np.random.default_rng(4)
    far = 0
    for tau in np.linspace(0.05, 0.95, 8):
        st = swing_state(gait, float(tau), rng, noise=0.05)
        uk, ua = (float(v) for v in ctrl.x_prev[KA_U])
        out = ctrl.update(ka_inputs(st, device))
        assert out.ok, out.reason
        x = ctrl.last_x
        assert x is not None and ctrl.model is not None
        fk, fa = ctrl.friction.resistance(float(st.qd[KNEE_INDEX]), float(st.qd[ANKLE_INDEX]), uk, ua)
        assert ctrl.last_friction_nm == (fk, fa)
        model = ctrl.model
        model.compute(st.q, st.qd)
        gen = model.B @ x[KA_U] + model.J_f.T @ st.socket_wrench - model.H
        tau_f = np.zeros(NQ)
        tau_f[KNEE_INDEX], tau_f[ANKLE_INDEX] = fk, fa
        np.testing.assert_allclose(np.linalg.solve(model.D, gen - tau_f), x[:NQ], atol=1e-6)
        far += float(np.max(np.abs(np.linalg.solve(model.D, gen) - x[:NQ]))) > 1.0
    assert far >= 6  # the friction moves the plan by more than 1 rad/s^2 on most ticks
