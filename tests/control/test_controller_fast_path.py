"""Issue 13's controller fast path gives the same bits as the calls it replaces: daqp's C
entry point against ``daqp.solve``, the model's terms written into the QP's own blocks
against an unbound model, and the controller's QP and torque against one whose model and
backend take the old paths (unbound model, ``daqp.solve``)."""

from __future__ import annotations

import daqp
import numpy as np
import pytest

import plugins.qp_backends as backends
from framework.config.device import DeviceSpec
from framework.gait import Gait, load_gait
from framework.model import DeviceModel
from framework.signals import EstimatedState, QpStatus
from plugins.id_clf_qp import N_VAR, IdClfQp, IdClfQpForceEstimate, IdClfQpNoSensor
from plugins.qp_backends import DaqpC, DaqpNative
from tests.control.knee_qp import GAIT, knee_inputs, make_knee_qp
from tests.control.states import stance_state, swing_state


@pytest.fixture(scope="module")
def gait() -> Gait:
    return load_gait(GAIT)


def _states(device: DeviceSpec, gait: Gait, n: int, seed: int) -> list[EstimatedState]:
    rng = np.random.default_rng(seed)
    m = DeviceModel(device)
    return [stance_state(m, gait, rng.uniform(0.02, 0.98), rng, noise=0.3) if i % 2
            else swing_state(gait, rng.uniform(0.02, 0.98), rng, 0.4) for i in range(n)]


def _old_paths(ctrl: IdClfQp) -> IdClfQp:
    """The controller's model unbound from the QP blocks (D and J_h copied per tick) and its
    backend on ``daqp.solve``: the code paths before issue 13's controller step."""
    assert ctrl.model is not None and isinstance(ctrl.backend, DaqpNative)
    ctrl.model.D = ctrl.model.D.copy()
    ctrl.model.J_h = ctrl.model.J_h.copy()
    ctrl.backend._c = None
    return ctrl


def test_c_entry_point_is_used_for_the_installed_daqp() -> None:
    backend = DaqpNative(N_VAR, 5, 1, warm_start=False)
    assert backend._c is not None  # the layout matches and the probe solve agreed bit for bit


def test_c_entry_point_equals_daqp_solve_bit_for_bit(device: DeviceSpec, gait: Gait) -> None:
    """Controller problems (stance, swing, a saturated torque box) and an infeasible one:
    x, multipliers, cost, exit flag and iterations all equal."""
    ctrl = make_knee_qp(IdClfQp, device, torque_limit_scale=0.15)
    backend = ctrl.backend
    assert isinstance(backend, DaqpNative) and backend._c is not None
    flags = set()
    for st in _states(device, gait, 40, 21):
        ctrl.update(knee_inputs(st, 3.0))  # writes the problem into the backend's arrays
        ref = daqp.solve(ctrl._h, ctrl._f, backend.A, backend.bu, backend.bl, backend.sense, eq_reduction=1)
        flag, iters = backend._c.solve(ctrl._h, ctrl._f)
        assert (flag, iters) == (ref[2], ref[3]["iterations"])
        assert backend._c.result.fval == ref[1]
        assert backend._c.x.tobytes() == np.asarray(ref[0]).tobytes()
        assert backend._c.lam.tobytes() == np.asarray(ref[3]["lam"]).tobytes()
        flags.add(flag)
    ctrl.u_max = -1.0  # empty torque box
    ctrl.update(knee_inputs(_states(device, gait, 1, 5)[0], 3.0))
    ref = daqp.solve(ctrl._h, ctrl._f, backend.A, backend.bu, backend.bl, backend.sense, eq_reduction=1)
    assert backend._c.solve(ctrl._h, ctrl._f)[0] == ref[2] < 0
    assert flags <= {1, 2} and len(flags) >= 1


@pytest.mark.parametrize("cls", [IdClfQp, IdClfQpNoSensor, IdClfQpForceEstimate])
def test_controller_fast_path_equals_old_paths_bit_for_bit(device: DeviceSpec, gait: Gait,
                                                           cls: type[IdClfQp]) -> None:
    # the numpy tick (kernel=False): qp_tick's own agreement is tests/plugins/test_id_clf_qp_kernel.py
    new = make_knee_qp(cls, device, torque_limit_scale=0.3, kernel=False)
    old = _old_paths(make_knee_qp(cls, device, torque_limit_scale=0.3, kernel=False))
    statuses = set()
    for st in _states(device, gait, 60, 22):
        a, b = new.update(knee_inputs(st, 2.0)), old.update(knee_inputs(st, 2.0))
        assert np.float64(a.torque_nm["knee"]).tobytes() == np.float64(b.torque_nm["knee"]).tobytes()
        assert (a.qp_status, a.qp_iterations, a.ok) == (b.qp_status, b.qp_iterations, b.ok)
        for name in ("clf_v", "clf_vdot", "clf_bound", "delta"):
            assert np.float64(getattr(a, name)).tobytes() == np.float64(getattr(b, name)).tobytes(), name
        assert new._h.tobytes() == old._h.tobytes() and new._a_eq.tobytes() == old._a_eq.tobytes()
        statuses.add(a.qp_status)
    assert QpStatus.SOLVED in statuses


def test_solutions_are_fresh_arrays(device: DeviceSpec, gait: Gait) -> None:
    """The C path solves into one buffer; each result the caller keeps is its own copy."""
    ctrl = make_knee_qp(IdClfQp, device)
    states = _states(device, gait, 2, 23)
    ctrl.update(knee_inputs(states[0], 1.0))
    first = ctrl.last_x
    assert first is not None
    kept = first.copy()
    ctrl.update(knee_inputs(states[1], 1.0))
    assert ctrl.last_x is not first
    assert first.tobytes() == kept.tobytes()


def test_unknown_daqp_version_falls_back_to_the_wrapper(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(backends.metadata, "version", lambda name: "0.0.1")
    backend = DaqpNative(3, 1, 0, warm_start=False)
    assert backend._c is None
    backend.buffers.a_eq[:] = (1.0, 1.0, 1.0)
    backend.buffers.b_eq[:] = 3.0
    res = backend.solve_buffers(np.eye(3), np.zeros(3), None)
    assert res.status == QpStatus.SOLVED and res.x is not None
    np.testing.assert_allclose(res.x, [1.0, 1.0, 1.0], atol=1e-12)


def test_wrong_sizes_are_refused_before_the_c_call() -> None:
    backend = DaqpNative(N_VAR, 5, 1, warm_start=False)
    c = backend._c
    assert isinstance(c, DaqpC)
    with pytest.raises(ValueError, match="sizes differ"):
        c.point_at(np.eye(3), np.zeros(3), np.zeros((1, 3)), np.zeros(4), np.zeros(4), np.zeros(4, np.int32))
    h, f, a, bu, bl = np.eye(N_VAR), np.zeros(N_VAR), np.zeros((6, N_VAR)), np.zeros(16), np.zeros(16)
    with pytest.raises(ValueError, match="int32 sense"):
        c.point_at(h, f, a, bu, bl, np.zeros(16, np.int64))
    with pytest.raises(ValueError, match="C-contiguous"):
        c.point_at(np.asfortranarray(h + np.triu(h, 1)), f, a, bu, bl, np.zeros(16, np.intc))
    with pytest.raises(ValueError, match=r"needs H \(10, 10\) and f \(10,\), got \(9, 9\)"):
        backend.solve_buffers(np.eye(9), np.zeros(9), None)


def test_model_terms_written_into_caller_buffers(device: DeviceSpec) -> None:
    bound, free = DeviceModel(device, include_armature=True), DeviceModel(device, include_armature=True)
    block = np.zeros((5, 12))
    stack = np.zeros((4, 5))
    bound.write_terms_into(d=block[:, 2:7], j_h=stack[1:4])
    rng = np.random.default_rng(24)
    for _ in range(20):
        q, qd = rng.normal(0, 0.6, 5), rng.normal(0, 2.0, 5)
        bound.compute(q, qd)
        free.compute(q, qd)
        assert block[:, 2:7].tobytes() == free.D.tobytes()
        assert stack[1:4].tobytes() == free.J_h.tobytes()
        assert bound.H.tobytes() == free.H.tobytes()
        assert bound.Jdot_h_qd.tobytes() == free.Jdot_h_qd.tobytes()
    assert np.all(block[:, :2] == 0.0) and np.all(block[:, 7:] == 0.0) and np.all(stack[0] == 0.0)
    with pytest.raises(ValueError, match=r"D buffer must be \(5, 5\)"):
        bound.write_terms_into(d=np.zeros((5, 4)))
    with pytest.raises(ValueError, match="J_h buffer"):
        bound.write_terms_into(j_h=np.zeros((3, 5), dtype=np.float32))
