"""The Python glue around the controller's compiled tick, made cheaper (docs/decisions/
performance.md, "Controller, fourth step"), held to what it replaces bit for bit:
``JointLimits.window_within`` against ``torque_window``, the controller's cached window
when the limits or the torque box change, and ``DeviceModel.compute`` against the plain
Pinocchio sequence it wraps."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

import plugins.id_clf_qp as id_clf_qp
from framework.config.device import DeviceSpec
from framework.config.models import SafetyConfig
from framework.controller import ControlInputs, ControllerContext
from framework.gait import load_gait
from framework.limits import JointLimits, joint_limits
from framework.model import PLANAR_ROWS, DeviceModel
from framework.signals import EstimatedState, SensorFrame
from plugins.id_clf_qp import IdClfQp
from tests.control.knee_qp import GAIT, SUBJECT
from tests.control.states import stance_state, swing_state

ROOT = Path(__file__).resolve().parents[2]


def _bits(pair: tuple[float, float]) -> tuple[bytes, bytes]:
    return struct.pack("<d", pair[0]), struct.pack("<d", pair[1])  # -0.0 and NaN payloads count


def _applied_values(lim: JointLimits, rng: np.random.Generator) -> list[float | None]:
    p, s = lim.torque_nm, lim.step_nm
    edges = [None, math.nan, math.inf, -math.inf, 0.0, -0.0, 5e-324, -5e-324, 1e300, -1e300]
    for c in (p, -p, 50.0, -50.0, 0.5 * p, -0.5 * p):  # at, just inside and beyond the peaks
        edges += [c, c - s, c + s, c - 2 * s, c + 2 * s, math.nextafter(c, math.inf),
                  math.nextafter(c, -math.inf), math.nextafter(c - s, math.inf), math.nextafter(c + s, -math.inf)]
    return edges + [float(v) for v in rng.uniform(-1.5 * p, 1.5 * p, 3000)]


@pytest.mark.parametrize("peak_nm", [None, 50.0, 96.0, 200.0, 1e-3, 0.0, -0.0, -5.0, math.inf])
def test_window_within_is_torque_window_bit_for_bit(device: DeviceSpec, peak_nm: float | None) -> None:
    limits = joint_limits(SafetyConfig(), device, ("knee", "ankle"), 166.0)
    rng = np.random.default_rng(7)
    checked = 0
    for lim in (*limits.values(), JointLimits(96.0, 1920.0, 0.0, -1.0, 1.0), JointLimits(0.0, 1.0, 1e-3, -1.0, 1.0)):
        window = lim.window_within(peak_nm)
        for applied in _applied_values(lim, rng):
            assert _bits(window(applied)) == _bits(lim.torque_window(applied, peak_nm)), (lim, peak_nm, applied)
            checked += 1
    assert checked == 4 * (10 + 6 * 9 + 3000)


def test_window_within_keeps_the_slew_rule(device: DeviceSpec) -> None:
    lim = joint_limits(SafetyConfig(), device, ("knee",), 166.0)["knee"]
    w = lim.window_within(50.0)
    assert w(None) == (-50.0, 50.0) and w(math.nan) == (-50.0, 50.0)
    assert w(10.0) == (10.0 - lim.step_nm, 10.0 + lim.step_nm)
    assert w(90.0) == (90.0 - lim.step_nm,) * 2  # beyond its own peak: one step down
    assert w(-90.0) == (-90.0 + lim.step_nm,) * 2


def _inputs(state: EstimatedState, applied: float) -> ControlInputs:
    return ControlInputs(state.t_s, 1 / 166, state, SensorFrame(state.t_s, {}, None, None, None),
                         {"ankle": 2.5}, {"knee": applied})


def test_cached_window_follows_u_max_and_limits(device: DeviceSpec) -> None:
    """The compiled path's window is built once per (limits, u_max): a changed u_max or a new
    set of limits is the next tick's window, as ``torque_window`` gives it."""
    limits = joint_limits(SafetyConfig(), device, ("knee", "ankle"), 166.0)
    ctrl = IdClfQp.from_params({"epsilon": 0.025}, "knee")
    assert isinstance(ctrl, IdClfQp)
    ctrl.configure(ControllerContext("knee", 166.0, device, SUBJECT, GAIT, limits=limits))
    assert ctrl._fused_output and ctrl.limits is not None
    st = stance_state(DeviceModel(device), load_gait(GAIT), 0.3, np.random.default_rng(3))
    seen = set()
    for u_max, lim, applied in ((80.0, ctrl.limits, 70.0), (30.0, ctrl.limits, 29.0), (30.0, ctrl.limits, 45.0),
                                (80.0, JointLimits(60.0, 3000.0, 3.0, -1.0, 1.0), 10.0)):
        ctrl.u_max, ctrl.limits = u_max, lim
        out = ctrl.update(_inputs(st, applied))
        assert out.ok
        low, high = lim.torque_window(applied, u_max)
        bl, bu = ctrl.backend.buffers.lb, ctrl.backend.buffers.ub  # type: ignore[union-attr]
        assert (bl[id_clf_qp.U], bu[id_clf_qp.U]) == (low, high)
        assert low <= out.torque_nm["knee"] <= high
        seen.add((low, high))
    assert len(seen) == 4


def test_compute_is_the_pinocchio_sequence_bit_for_bit(device: DeviceSpec) -> None:
    """D, H, J_f, J_h and Jdot_h qd from ``compute`` equal the Pinocchio calls it wraps, made
    here on a second model, bit for bit, with and without the armature."""
    rng = np.random.default_rng(11)
    gait = load_gait(GAIT)
    states: list[EstimatedState | None] = [stance_state(DeviceModel(device), gait, tau, rng)
                                           for tau in (0.1, 0.5, 0.9)]
    states += [swing_state(gait, tau, rng) for tau in (0.2, 0.7)] + [None] * 40
    for armature in (True, False):
        dm = DeviceModel(device, include_armature=armature)
        ref = DeviceModel(device, include_armature=armature)
        model, data = ref.model, ref.data
        lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        for st in states:
            if st is None:
                q, qd = rng.uniform(-1.0, 1.0, 5), rng.uniform(-3.0, 3.0, 5)
            else:
                q, qd = st.q, st.qd
            dm.compute(q, qd)
            m = pin.crba(model, data, q).copy()
            m = np.triu(m) + np.triu(m, 1).T
            d = m + np.diag(ref.armature) if armature else m
            h = pin.nonLinearEffects(model, data, q, qd).copy()
            pin.computeJointJacobiansTimeVariation(model, data, q, qd)
            pin.updateFramePlacements(model, data)
            jf = pin.getFrameJacobian(model, data, ref._socket_id, lwa)[PLANAR_ROWS]
            jh = pin.getFrameJacobian(model, data, ref._sole_id, lwa)[PLANAR_ROWS]
            jdqd = np.dot(pin.getFrameJacobianTimeVariation(model, data, ref._sole_id, lwa)[PLANAR_ROWS], qd)
            for got, want in ((dm.D, d), (dm.H, h), (dm.J_f, jf), (dm.J_h, jh), (dm.Jdot_h_qd, jdqd)):
                assert got.tobytes() == np.ascontiguousarray(want).tobytes()
            assert dm.pose("toe") == ref.pose("toe")
