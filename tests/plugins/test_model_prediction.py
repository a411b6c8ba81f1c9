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
from framework.estimation import FLAT_FOOT_RAD, socket_wrench_world
from framework.model import DeviceModel
from framework.signals import Domain, EstimatedState, SampleMeta, Wrench
from hal.sim.sensors import LoadCellModel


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


@pytest.mark.parametrize("foot_pitch", [-0.25, -0.05, 0.0, 0.05, 0.3])
def test_qp_contact_point_is_the_heel_or_toe_frame_it_rests_on(walk: Capture, foot_pitch: float) -> None:
    """The QP's rolled-foot contact rows (J_c, Jdot_c qd) are the model's heel / toe frame's (the
    point the ground wrench then acts at), and the sole point's within FLAT_FOOT_RAD of flat."""
    ctrl = walk.controller
    model = ctrl.model
    assert model is not None
    knee, ankle = 0.3, 0.1
    q = np.array([0.1, 0.9, foot_pitch - knee + ankle, knee, ankle])  # foot = pitch + knee - ankle
    qd = np.array([0.4, -0.2, 1.5, -2.0, 3.0])
    model.compute(q, qd)
    state = EstimatedState(0.0, q, qd, Domain.STANCE, 0.5, np.zeros(3), np.zeros(3), True)
    jc, jdc = ctrl._contact(state, model, True)
    frame = "sole" if abs(foot_pitch) <= FLAT_FOOT_RAD else ("heel" if foot_pitch < 0 else "toe")
    np.testing.assert_allclose(jc, model.frame_jacobian(frame), atol=1e-12)
    np.testing.assert_allclose(jdc, model.frame_jdot_qd(frame), atol=1e-10)


def test_load_cell_reading_maps_back_to_the_wrench_at_the_socket_origin(walk: Capture) -> None:
    """The simulated load cell (sensor frame, at its mount) and the estimator's conversion are
    inverses at any socket pitch: F_f reaches the QP about the model's base origin."""
    world = walk.world
    # AMPRO3's cell sits at the socket origin; an offset, pitched mount tests the lever arms too
    mount = world.device.load_cell.model_copy(update={"x_m": 0.03, "z_m": -0.05, "pitch_rad": 0.2})
    device = world.device.model_copy(update={"load_cell": mount})
    sensor = LoadCellModel(world.sim.sensors.load_cell, mount, True, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    for _ in range(20):
        wrench = rng.normal(0.0, [100.0, 600.0, 30.0])
        pitch = float(rng.uniform(-0.8, 0.8))
        fx, fy, fz, mx, my, mz = sensor.sample(0.0, wrench, pitch).tolist()
        back = socket_wrench_world(Wrench(fx, fy, fz, mx, my, mz, SampleMeta(0.0, 0.0, 0)), pitch, device)
        np.testing.assert_allclose(back, wrench, atol=1e-9)
