"""Does the knee QP's model predict the plant? (docs/decisions/control.md, "modelcheck")

Ground truth: Pinocchio's forward dynamics of the controllers' model, given the plant's true
state and the true generalised forces (socket wrench at the base, ground wrench at the sole
point through J_h, motor, friction and stops), against the plant's own acceleration. If a
sign, frame, reference point, unit or sample time differed between the model and the plant,
these would disagree far beyond the 3 % parameter perturbation.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.model_check import Capture, analyse, capture, forward, switch, tick_inputs, true_qdd
from framework.model import DeviceModel


@pytest.fixture(scope="module")
def walk() -> Capture:
    # 3 s of the rubber floor, force-sensing QP: two foot strikes, stance and swing
    return capture("sim_rubber_floor.yaml", [], 3.0)


def _generalised(model: DeviceModel, S: dict[str, np.ndarray], i: int) -> np.ndarray:
    model.compute(S["q0"][i], S["qd0"][i])
    tau = model.J_h.T @ S["ground_sole"][i]
    tau[:3] += S["socket"][i]
    tau[3:] += S["applied"][i] + S["passive"][i]
    return tau


def test_model_with_plant_parameters_reproduces_every_plant_step(walk: Capture) -> None:
    _, S = walk.arrays()
    model = DeviceModel(walk.world.plant_device, include_armature=True)
    err = max(float(np.abs(model.forward_dynamics(S["q0"][i], S["qd0"][i], _generalised(model, S, i))
                           - S["qdd"][i]).max()) for i in range(0, len(S["dt"]), 5))
    assert err < 1e-8  # the plant's own accelerations (up to ~300 rad/s^2), to rounding


def test_nominal_model_predicts_with_true_inputs_within_its_parameter_error(walk: Capture) -> None:
    T, S = walk.arrays()
    model = DeviceModel(walk.world.device, include_armature=True)
    heel, toe = walk.world.device.foot.heel_x_m, walk.world.device.foot.toe_x_m
    errs, signal = [], []
    for k in range(len(T["t"]) - 1):
        if T["ok"][k] and T["domain"][k + 1] == T["domain"][k]:
            a = true_qdd(T, S, k)
            _, true, _ = tick_inputs(T, S, k, walk.source, heel, toe)
            errs.append(forward(model, true, heel, toe) - a)
            signal.append(a)
    e, s = np.array(errs), np.array(signal)
    knee_rms, knee_signal = np.sqrt((e[:, 3] ** 2).mean()), np.sqrt((s[:, 3] ** 2).mean())
    # measured 0.8 against 40 rad/s^2: the 3 % perturbation of masses, inertias and the rotor
    assert knee_rms < 0.05 * knee_signal
    # the QP's own plan misses by ~30x more (its inputs, not its model's physics)
    plan = np.array([T["x"][k][:5] - true_qdd(T, S, k) for k in range(len(T["t"]) - 1)
                     if T["ok"][k] and T["domain"][k + 1] == T["domain"][k]])
    assert np.sqrt((plan[:, 3] ** 2).mean()) > 10 * knee_rms


def test_friction_is_the_swing_knee_error_and_the_phase_term_carries_stance_pitch(walk: Capture) -> None:
    res = analyse(walk)
    swing, stance = res["non_stance"], res["stance"]
    plan = swing["QP plan (decision vector)"]["knee"]
    # the friction and gear losses the model omits by design (control.md "Model scope")
    assert swing["QP's inputs, true friction + gear losses + stops"]["knee"] < 0.6 * plan
    assert swing["true inputs, QP's friction + gear losses + stops"]["knee"] > 0.7 * plan
    # in stance the output's acceleration error through the socket pitch (phase Jacobian) is
    # larger than through the knee itself
    per = stance["output accel error J_y (plan - plant) per coordinate"]
    assert per["pitch"] > per["knee"] > 0.0


def test_switch_replaces_one_input_only(walk: Capture) -> None:
    T, S = walk.arrays()
    k = next(k for k in range(len(T["t"]) - 1) if T["stance"][k] and T["ok"][k])
    foot = walk.world.device.foot
    qp, true, _ = tick_inputs(T, S, k, "sensed", foot.heel_x_m, foot.toe_x_m)
    out = switch(qp, true, ("ground_fz",))
    assert out["ground"] == ("fz_my", (true["ground"][1][1], qp["ground"][1][1]))
    assert out["socket"] is qp["socket"] and out["q"] is qp["q"]
    back = switch(true, qp, ("ground_fx",))
    assert back["ground"][0] == "fz_my"
