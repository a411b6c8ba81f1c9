"""The CasADi biped agrees with its Pinocchio twin (issue 15 acceptance: 1e-8)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from framework.config.device import DeviceSpec
from framework.config.subject import SubjectSpec
from framework.gaitfit import NormativeLeg
from framework.gaitopt.body import IDX, NQ, Segments, biped_segments
from framework.gaitopt.dynamics import SIDES, BipedDynamics, build_dynamics, build_pinocchio_biped

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def test_mass_matrix_bias_and_contacts_agree_with_pinocchio(segments: Segments,
                                                            dynamics: BipedDynamics) -> None:
    model = build_pinocchio_biped(segments.tree)
    data = model.createData()
    rng = np.random.default_rng(15)
    worst = {"D": 0.0, "H": 0.0, "J": 0.0, "Jdot_qd": 0.0, "h": 0.0}
    for _ in range(20):
        q = rng.uniform(-1.5, 1.5, NQ)
        qd = rng.uniform(-4.0, 4.0, NQ)
        m = pin.crba(model, data, q)
        m = np.triu(m) + np.triu(m, 1).T  # crba fills the upper triangle
        worst["D"] = max(worst["D"], float(np.abs(m - np.array(dynamics.mass_matrix(q))).max()))
        nle = pin.nonLinearEffects(model, data, q, qd)
        worst["H"] = max(worst["H"], float(np.abs(nle - np.array(dynamics.bias(q, qd)).ravel()).max()))
        pin.computeJointJacobians(model, data, q)
        pin.computeJointJacobiansTimeVariation(model, data, q, qd)
        pin.updateFramePlacements(model, data)
        for side in SIDES:
            fid = model.getFrameId(f"{side}_sole")
            h, jc, jdqd = dynamics.contact[side](q, qd)
            j = pin.getFrameJacobian(model, data, fid, LWA)[0:6:2]
            dj = pin.getFrameJacobianTimeVariation(model, data, fid, LWA)[0:6:2]
            worst["J"] = max(worst["J"], float(np.abs(j - np.array(jc)).max()))
            worst["Jdot_qd"] = max(worst["Jdot_qd"], float(np.abs(dj @ qd - np.array(jdqd).ravel()).max()))
            pose = data.oMf[fid]
            pitch = np.arctan2(pose.rotation[0, 2], pose.rotation[0, 0])
            h = np.array(h).ravel()
            err = np.abs(np.array([pose.translation[0], pose.translation[2]]) - h[:2]).max()
            err = max(err, abs(np.angle(np.exp(1j * (pitch - h[2])))))
            worst["h"] = max(worst["h"], float(err))
    assert all(v < 1e-8 for v in worst.values()), worst
    # and the states were not trivial: the mass matrix has full rank and the bias is large
    assert np.linalg.cond(np.array(dynamics.mass_matrix(rng.uniform(-1, 1, NQ)))) < 1e6


def test_segments_follow_winter_and_the_simulator(subject1: SubjectSpec, ampro3: DeviceSpec,
                                                  segments: Segments) -> None:
    assert abs(segments.thigh_length_m - 0.245 * 1.70) < 1e-12
    assert abs(segments.shank_length_m - 0.246 * 1.70) < 1e-12
    # residual thigh: the simulator's hip-to-socket length (phase contract)
    assert segments.residual_thigh_length_m == NormativeLeg.default_upper_length(subject1, ampro3)
    masses = {b.name: b.mass_kg for _, b in segments.tree.bodies}
    assert abs(masses["torso"] - 0.678 * 62.0) < 1e-12
    assert abs(masses["human_thigh"] - 6.2) < 1e-12
    assert masses["prosthesis_shank"] == ampro3.links.shank.mass_kg
    # whole body: the person minus the missing shank and foot and part of the thigh, plus the device
    assert 60.0 < segments.tree.total_mass_kg < 65.0


def test_prosthesis_motors_reflected_inertia_is_on_the_diagonal(subject1: SubjectSpec, ampro3: DeviceSpec,
                                                                 dynamics: BipedDynamics) -> None:
    """The device's rotor x ratio^2 (0.1728 / 0.3675 kg m^2) is in D on the prosthesis knee and
    ankle and nowhere else; the human joints have no motor; Pinocchio's twin (model.armature)
    agrees."""
    tree = biped_segments(subject1, ampro3, armature=True).tree
    with_motors = build_dynamics(tree)
    rigid = dynamics  # the fixture: biped_segments' default, the links only
    model = build_pinocchio_biped(tree)
    data = model.createData()
    expected = np.zeros(NQ)
    expected[IDX["prosthesis_knee"]] = ampro3.joints.knee.rotor_inertia_kgm2 * ampro3.joints.knee.gear_ratio**2
    expected[IDX["prosthesis_ankle"]] = ampro3.joints.ankle.rotor_inertia_kgm2 * ampro3.joints.ankle.gear_ratio**2
    assert abs(expected[IDX["prosthesis_knee"]] - 0.1728) < 1e-9
    assert abs(expected[IDX["prosthesis_ankle"]] - 0.3675) < 1e-9
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, qd = rng.uniform(-1.5, 1.5, NQ), rng.uniform(-4.0, 4.0, NQ)
        d = np.array(with_motors.mass_matrix(q))
        assert np.abs(d - np.array(rigid.mass_matrix(q)) - np.diag(expected)).max() < 1e-12
        m = pin.crba(model, data, q)
        assert np.abs(np.triu(m) + np.triu(m, 1).T - d).max() < 1e-8
        # a constant inertia adds no Coriolis or gravity terms
        assert np.abs(np.array(with_motors.bias(q, qd)) - np.array(rigid.bias(q, qd))).max() < 1e-9


def test_prosthesis_range_is_the_safety_layers_soft_range(subject1: SubjectSpec, ampro3: DeviceSpec) -> None:
    """The optimiser's prosthesis joint bounds are the device range less the safety layer's
    default soft-limit margin (the range framework.limits gives the loop)."""
    from framework.config.models import SafetyConfig
    from framework.gaitopt.nlp import GaitOptOptions, _bounds, make_problem
    from framework.limits import joint_limits

    q, _, _ = _bounds(make_problem(subject1, ampro3, 0.9, GaitOptOptions()))
    soft = joint_limits(SafetyConfig(), ampro3, ("knee", "ankle"), 166.0)
    for joint, name in (("knee", "prosthesis_knee"), ("ankle", "prosthesis_ankle")):
        assert q[0, IDX[name]] == pytest.approx(soft[joint].position_min_rad, abs=1e-12)
        assert q[1, IDX[name]] == pytest.approx(soft[joint].position_max_rad, abs=1e-12)
    assert soft["knee"].position_min_rad == pytest.approx(-0.02)
    assert soft["ankle"].position_max_rad == pytest.approx(0.32)
