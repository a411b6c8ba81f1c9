"""The knee ID-CLF-QP plans within the safety layer's limits: its torque box is this tick's
window (peak and slew from the torque written last tick, framework/limits.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from framework.config.device import DeviceSpec
from framework.config.models import SafetyConfig
from framework.config.subject import SubjectSpec
from framework.controller import ControlInputs, ControllerContext
from framework.gait import Gait, load_gait
from framework.limits import joint_limits
from framework.signals import EstimatedState, QpStatus, SensorFrame
from plugins.id_clf_qp import IdClfQp, U
from plugins.qp_backends import QpResult
from tests.control.states import stance_state, swing_state

ROOT = Path(__file__).resolve().parents[2]
GAIT = str(ROOT / "configs/gaits/normative.yaml")
SUBJECT = SubjectSpec(name="s", height_m=1.7, mass_kg=62.0)


def make(device: DeviceSpec, **params: object) -> IdClfQp:
    ctrl = IdClfQp.from_params({"epsilon": 0.025, **params}, "knee")
    assert isinstance(ctrl, IdClfQp)
    limits = joint_limits(SafetyConfig(), device, ("knee", "ankle"), 166.0)
    ctrl.configure(ControllerContext("knee", 166.0, device, SUBJECT, GAIT, limits=limits))
    return ctrl


def tick(state: EstimatedState, applied: dict[str, float]) -> ControlInputs:
    return ControlInputs(state.t_s, 1 / 166, state, SensorFrame(state.t_s, {}, None, None, None),
                         {"ankle": 5.0}, applied)


def test_the_torque_stays_within_the_slew_of_the_written_torque(device: DeviceSpec) -> None:
    gait: Gait = load_gait(GAIT)
    planned, free = make(device), make(device, plan_within_limits=False)
    assert planned.model is not None
    step = planned.u_max / 0.05 / 166.0
    rng = np.random.default_rng(4)
    bound = 0
    for i in range(40):
        tau = float(rng.uniform(0.05, 0.95))
        state = stance_state(planned.model, gait, tau, rng, noise=0.05) if i % 2 else swing_state(gait, tau, rng)
        applied = {"knee": float(rng.uniform(-80.0, 80.0))}
        out, want = planned.update(tick(state, applied)), free.update(tick(state, applied))
        assert out.ok and want.ok
        gap = out.torque_nm["knee"] - applied["knee"]
        assert abs(gap) <= step * (1 + 1e-12)
        if abs(want.torque_nm["knee"] - applied["knee"]) > step + 1e-6:
            bound += 1  # the window binds: a full step toward what the unwindowed QP wanted
            assert gap == pytest.approx(np.sign(want.torque_nm["knee"] - applied["knee"]) * step, abs=1e-9)
        else:  # the window does not bind: the same optimum
            assert out.torque_nm["knee"] == pytest.approx(want.torque_nm["knee"], abs=1e-6)
    assert bound >= 10 and planned.window_retries == 0
    # nothing written yet (first tick) or planning off: the full box
    assert make(device).update(tick(state, {})).ok


def test_a_window_the_solver_refuses_is_solved_on_the_full_box_and_clamped(device: DeviceSpec) -> None:
    gait = load_gait(GAIT)
    ctrl = make(device)
    assert ctrl.model is not None
    state = stance_state(ctrl.model, gait, 0.4, np.random.default_rng(3), noise=0.02)
    real = ctrl.backend.solve_buffers
    boxes: list[tuple[float, float]] = []

    def narrow_refused(h: np.ndarray, f: np.ndarray, x0: np.ndarray) -> QpResult:
        buf = ctrl.backend.buffers
        assert buf is not None
        boxes.append((float(buf.lb[U]), float(buf.ub[U])))
        if buf.ub[U] < ctrl.u_max:
            return QpResult(None, QpStatus.INFEASIBLE, 0, 0.0)
        return real(h, f, x0)

    ctrl.backend.solve_buffers = narrow_refused  # type: ignore[method-assign]
    ctrl.backend.solve_prepared = lambda h, f: narrow_refused(h, f, ctrl.x_prev)  # type: ignore[union-attr]
    out = ctrl.update(tick(state, {"knee": 0.0}))
    step = ctrl.u_max / 0.05 / 166.0
    assert out.ok and ctrl.window_retries == 1
    assert boxes == [(pytest.approx(-step), pytest.approx(step)), (-ctrl.u_max, ctrl.u_max)]
    assert abs(out.torque_nm["knee"]) <= step * (1 + 1e-12)
