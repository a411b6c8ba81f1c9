"""The committed optimised gaits: their reports say converged, their curves and phase are
consistent with the stored trajectory, and they load as gait files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from framework.config.device import DeviceSpec
from framework.config.loader import load_data_file
from framework.config.subject import SubjectSpec
from framework.gait import Bezier, StancePhase, bernstein_basis, load_gait, residual_thigh_length
from framework.gaitopt.body import IDX, biped_segments
from framework.gaitopt.dynamics import build_dynamics
from framework.signals import Domain
from tests.gaitopt.conftest import CONFIGS

SUBJECTS = ("subject1", "subject2")


def _files(subject: str) -> tuple[Path, dict, dict]:
    path = CONFIGS / "gaits" / f"optimized_{subject}.yaml"
    gait = yaml.safe_load(path.read_text())
    report = json.loads(path.with_suffix(".report.json").read_text())
    return path, gait, report


@pytest.mark.parametrize("subject", SUBJECTS)
def test_report_says_converged(subject: str) -> None:
    _, gait, report = _files(subject)
    assert report["converged"] is True
    assert report["ipopt"]["status"] == "Solve_Succeeded"
    assert report["residual_max"] <= report["residual_tolerance"] <= 1e-6
    assert all(v <= 1e-6 for v in report["residuals"].values())
    assert report["options"]["intervals"] >= 20
    assert gait["subject"] == report["subject"]["name"] == subject
    spec = load_data_file("subjects", subject, SubjectSpec, CONFIGS)
    assert abs(gait["phase"]["stance_duration_s"] - 60.0 / spec.cadence_steps_min) < 1e-12


@pytest.mark.parametrize("subject", SUBJECTS)
def test_curves_and_phase_match_the_trajectory(subject: str) -> None:
    _, gait, report = _files(subject)
    phase = gait["phase"]
    assert phase["variable"] == "hip_x"
    assert phase["stance_x_start_m"] < 0.0 < phase["stance_x_end_m"]
    doms = report["trajectory"]["domains"]
    t = np.array(doms["hs"]["t_s"])
    tau = (t - t[0]) / (t[-1] - t[0])
    degree = report["options"]["bezier_degree"]
    assert 5 <= degree <= 8  # FROST's 5-7, 8 with the reason in docs/decisions/gaitopt.md
    for joint in ("knee", "ankle"):
        for key in ("stance", "non_stance"):
            curve = Bezier(gait[key][joint])
            assert curve.degree == degree
        # non-stance is over time: the stored fit error is the curve against the trajectory
        q = np.array(doms["hs"]["q"])[IDX[f"prosthesis_{joint}"]]
        err = bernstein_basis(degree, tau) @ np.array(gait["non_stance"][joint]) - q
        assert abs(float(np.sqrt(np.mean(err**2))) - report["bezier_fit"]["non_stance"][joint]["rms_rad"]) < 1e-9
        # ends carry the trajectory (continuity through both impacts), to the output residual
        tol = report["residual_tolerance"]
        assert abs(gait["non_stance"][joint][0] - q[0]) < tol
        assert abs(gait["stance"][joint][-1] - q[0]) < tol
        assert abs(gait["stance"][joint][0] - q[-1]) < tol


@pytest.mark.parametrize("subject", SUBJECTS)
def test_loads_with_load_gait_and_its_phase_is_the_controllers(subject: str, ampro3: DeviceSpec) -> None:
    path, gait, report = _files(subject)
    loaded = load_gait(path)
    for domain, key in ((Domain.STANCE, "stance"), (Domain.NON_STANCE, "non_stance")):
        for joint in ("knee", "ankle"):
            assert np.array_equal(loaded.curve(domain, joint).alpha, np.array(gait[key][joint]))
    spec = load_data_file("subjects", subject, SubjectSpec, CONFIGS)
    assert loaded.phase.variable == "hip_x"
    assert loaded.phase.hip_to_socket_m == residual_thigh_length(spec, ampro3)
    # The controller's phase (socket over sole + thigh along the socket pitch) on the optimal
    # stance trajectory runs 0 -> 1 with the hip, as the curves were fitted over.
    dyn = build_dynamics(biped_segments(spec, ampro3).tree)
    names = dyn.frame_names
    q = np.array(report["trajectory"]["domains"]["ps"]["q"])
    phase = StancePhase(loaded.phase)
    taus = []
    for i in range(q.shape[1]):
        p = np.array(dyn.points(q[:, i]))
        socket_over_sole = p[0, names.index("socket")] - p[0, names.index("prosthesis_sole")]
        pitch = q[IDX["torso_pitch"], i] - q[IDX["residual_hip"], i]  # socket = residual thigh pitch
        taus.append(phase.coordinate(socket_over_sole, pitch))
    tau = (np.array(taus) - loaded.phase.stance_x_start_m) / loaded.phase.span_m
    assert abs(tau[0]) < 1e-9 and abs(tau[-1] - 1.0) < 1e-9
    assert np.all(np.diff(tau) > 0.0)


#: The committed curves are the optimum: the largest error of a curve against its own stored
#: trajectory (criterion 2 of docs/decisions/gaitopt.md, written before the runs).
FIT_MAX_RAD = 0.01


@pytest.mark.parametrize("subject", SUBJECTS)
def test_committed_curves_are_the_optimal_trajectory(subject: str, ampro3: DeviceSpec) -> None:
    path, _, report = _files(subject)
    loaded = load_gait(path)
    spec = load_data_file("subjects", subject, SubjectSpec, CONFIGS)
    dyn = build_dynamics(biped_segments(spec, ampro3).tree)
    names = dyn.frame_names
    doms = report["trajectory"]["domains"]
    # stance: the controller's own phase (StancePhase) on every stored point of ps
    q_ps = np.array(doms["ps"]["q"])
    phase = StancePhase(loaded.phase)
    tau_ps = []
    for i in range(q_ps.shape[1]):
        p = np.array(dyn.points(q_ps[:, i]))
        sos = p[0, names.index("socket")] - p[0, names.index("prosthesis_sole")]
        pitch = q_ps[IDX["torso_pitch"], i] - q_ps[IDX["residual_hip"], i]
        tau_ps.append(phase.tau(sos, pitch))
    # non-stance: time since the prosthesis lift-off over the stored duration
    t = np.array(doms["hs"]["t_s"])
    tau_hs = (t - t[0]) / loaded.phase.non_stance_duration_s
    q_hs = np.array(doms["hs"]["q"])
    worst = 0.0
    for domain, key, tau, q in ((Domain.STANCE, "stance", np.array(tau_ps), q_ps),
                                (Domain.NON_STANCE, "non_stance", tau_hs, q_hs)):
        for joint in ("knee", "ankle"):
            err = loaded.curve(domain, joint).values(tau) - q[IDX[f"prosthesis_{joint}"]]
            emax = float(np.abs(err).max())
            # the report states the same error
            assert abs(emax - report["bezier_fit"][key][joint]["max_rad"]) < 1e-6
            worst = max(worst, emax)
    assert worst <= FIT_MAX_RAD, f"{subject}: a committed curve misses its trajectory by {worst:.4f} rad"


@pytest.mark.parametrize("subject", SUBJECTS)
def test_committed_curves_stay_inside_the_range_they_were_planned_for(subject: str, ampro3: DeviceSpec) -> None:
    """Both domains' knee and ankle curves, densely sampled, stay inside the device range less the
    margin the report was optimised with (the safety layer's soft range from the third pass on,
    the device's hard range before it: older reports have no margin)."""
    _, gait, report = _files(subject)
    margin = report["options"].get("joint_limit_margin_rad", 0.0)
    tau = np.linspace(0.0, 1.0, 2001)
    for joint in ("knee", "ankle"):
        spec = getattr(ampro3.joints, joint)
        for domain in ("stance", "non_stance"):
            y = Bezier(gait[domain][joint]).values(tau)
            # the curve between collocation points may pass the bound by the interpolation error
            assert y.min() >= spec.position_min_rad + margin - 2e-3, (joint, domain, y.min())
            assert y.max() <= spec.position_max_rad - margin + 2e-3, (joint, domain, y.max())
