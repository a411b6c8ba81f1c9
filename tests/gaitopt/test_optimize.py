"""A coarse two-domain problem converges, its impacts are the rigid impact map, it is periodic
at the subject's speed, the gait file's curves carry the trajectory, and the cache answers a
repeated run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from framework.config.device import DeviceSpec
from framework.config.subject import SubjectSpec
from framework.gait import bernstein_basis
from framework.gaitopt.body import IDX, NQ, biped_segments
from framework.gaitopt.command import (
    GaitOptError,
    OptimizeResult,
    cache_key,
    load_inputs,
    optimize,
    report_path,
)
from framework.gaitopt.dynamics import build_dynamics
from framework.gaitopt.nlp import GaitOptOptions, impact_map
from tests.gaitopt.conftest import CONFIGS

#: Four intervals per domain, optimality tolerance 1e-4 (constraints still to 1e-6): checks the
#: machinery of the post-hoc problem, not the optimum (the committed gaits use 20 intervals, 1e-6
#: and the virtual constraints). The rigid, hard-range biped of passes 1-2: with the motors'
#: armature and the safety soft range (the defaults since the third pass) this coarse post-hoc
#: problem ended feasible but in Error_In_Step_Computation at 4 and 8 intervals and converged
#: with 11 mm of midpoint drift at 6 (measured, docs/decisions/gaitopt.md): its bang-bang optimum
#: is fragile on coarse grids. The default model is the committed gaits' (test_committed_gaits).
COARSE = GaitOptOptions(intervals=4, tol=1e-4, max_iter=500, virtual_constraints=False, armature=False,
                        joint_limit_margin_rad=0.0)
#: The virtual-constraint problem needs more points than a degree-6 curve has coefficients
#: (4 intervals did not converge in 500 iterations; 8 converge in about 200).
COARSE_VC = GaitOptOptions(intervals=8, tol=1e-4, max_iter=800, virtual_constraints=True)


@pytest.fixture(scope="module")
def coarse(tmp_path_factory: pytest.TempPathFactory) -> tuple[OptimizeResult, Path, Path]:
    root = tmp_path_factory.mktemp("gaitopt")
    out = root / "coarse.yaml"
    cache = root / "cache"
    return optimize(CONFIGS / "subjects" / "subject1.yaml", out, options=COARSE, cache_dir=cache), out, cache


def test_coarse_problem_converges(coarse: tuple[OptimizeResult, Path, Path]) -> None:
    result, out, _ = coarse
    r = result.report
    assert not result.cache_hit
    assert r["ipopt"]["status"] == "Solve_Succeeded"
    assert r["converged"] is True
    assert r["ipopt"]["iterations"] < COARSE.max_iter
    assert r["residual_max"] <= COARSE.constraint_tol
    assert set(r["residuals"]) >= {"dynamics", "contact", "collocation", "impact", "periodicity",
                                   "friction", "unilateral", "cop", "clearance", "strike"}
    # knots hold the foot exactly; midpoints drift by the collocation error (coarse grid: mm)
    assert r["contact_drift_m"] < 0.01
    assert json.loads(report_path(out).read_text())["cache_key"] == r["cache_key"]


def test_impacts_periodicity_and_speed(coarse: tuple[OptimizeResult, Path, Path],
                                      subject1: SubjectSpec, ampro3: DeviceSpec) -> None:
    r = coarse[0].report
    traj = r["trajectory"]
    dyn = build_dynamics(biped_segments(subject1, ampro3, r["options"]["armature"]).tree)
    doms = traj["domains"]
    for name, dom, side in (("human_strike", "ps", "human"), ("prosthesis_strike", "hs", "prosthesis")):
        q = np.array(doms[dom]["q"])[:, -1]
        qd = np.array(doms[dom]["qd"])[:, -1]
        plus, impulse = impact_map(dyn, q, qd, side)
        # to what the 1e-6 (body-weight scaled) constraint residual allows
        assert np.abs(plus - np.array(traj["impacts"][name]["qd_plus"])).max() < 1e-4
        assert np.abs(impulse - np.array(traj["impacts"][name]["impulse"])).max() < 1e-2
        assert impulse[1] >= 0.0  # the ground pushes
    # periodic one stride on, at the subject's speed over the subject's step time
    q_start = np.array(doms["ps"]["q"])[:, 0]
    q_end = np.array(doms["hs"]["q"])[:, -1]
    stride = subject1.walking_speed_m_s * 2 * 60.0 / subject1.cadence_steps_min
    assert abs(q_end[0] - q_start[0] - stride) < 1e-8
    assert np.abs(q_end[1:] - q_start[1:]).max() < 1e-8
    assert abs(doms["hs"]["t_s"][-1] - 120.0 / subject1.cadence_steps_min) < 1e-12
    # torques within their limits, ground force unilateral and inside the friction cone
    limits = np.array(list(r["torque_limits_nm"].values()))
    mu = r["terrain"]["friction"]
    for dom in doms.values():
        u = np.array(dom["torque_nm"])
        assert np.all(np.abs(u) <= limits[:, None] * (1 + 1e-6))
        fx, fz, _ = np.array(dom["ground_wrench"])
        # the wrench is scaled by body weight (~620 N) in the NLP: 1e-6 there is ~1e-3 N
        assert np.all(fz >= -1e-3)
        assert np.all(np.abs(fx) <= mu * fz + 1e-3)
    assert r["torque_limits_nm"]["prosthesis_knee"] == ampro3.joints.knee.torque_limit_nm
    assert len(traj["coordinates"]) == NQ


def test_gait_file_curves_follow_the_trajectory(coarse: tuple[OptimizeResult, Path, Path],
                                               subject1: SubjectSpec, ampro3: DeviceSpec) -> None:
    result, out, _ = coarse
    gait = yaml.safe_load(out.read_text())
    r = result.report
    phase = gait["phase"]
    assert phase["variable"] == "hip_x"
    assert phase["stance_x_start_m"] < 0.0 < phase["stance_x_end_m"]
    doms = r["trajectory"]["domains"]
    q_ps = np.array(doms["ps"]["q"])
    # the phase is the hip (base origin) over the prosthesis sole point
    dyn = build_dynamics(biped_segments(subject1, ampro3).tree)
    sole = np.array([float(dyn.contact["prosthesis"](q_ps[:, i], np.zeros(NQ))[0][0])
                     for i in range(q_ps.shape[1])])
    tau = (q_ps[0] - sole - phase["stance_x_start_m"]) / (phase["stance_x_end_m"] - phase["stance_x_start_m"])
    assert abs(tau[0]) < 1e-6 and abs(tau[-1] - 1.0) < 1e-6
    for joint in ("knee", "ankle"):
        alpha = np.array(gait["stance"][joint])
        assert alpha.size == COARSE.bezier_degree + 1
        y = bernstein_basis(COARSE.bezier_degree, tau) @ alpha
        err = np.sqrt(np.mean((y - q_ps[IDX[f"prosthesis_{joint}"]]) ** 2))
        assert abs(err - r["bezier_fit"]["stance"][joint]["rms_rad"]) < 1e-6
        # continuous through both impacts
        assert abs(gait["stance"][joint][-1] - gait["non_stance"][joint][0]) < 1e-9
        assert abs(gait["non_stance"][joint][-1] - gait["stance"][joint][0]) < 1e-9


def test_repeated_run_comes_from_the_cache(coarse: tuple[OptimizeResult, Path, Path], tmp_path: Path) -> None:
    first, _, cache = coarse
    # into a directory that does not exist yet, as a run that misses the cache may
    again = optimize(CONFIGS / "subjects" / "subject1.yaml", tmp_path / "new" / "again.yaml", options=COARSE,
                     cache_dir=cache)
    assert again.cache_hit and (tmp_path / "new" / "again.report.json").is_file()
    assert again.report["cache_key"] == first.report["cache_key"]
    assert again.gait["stance"] == first.gait["stance"]
    assert again.report["gait"] == "again"
    assert yaml.safe_load((tmp_path / "new" / "again.yaml").read_text())["name"] == "again"
    # another option is another key (checked without solving: the key only)
    inputs = load_inputs(CONFIGS / "subjects" / "subject1.yaml")
    assert cache_key(inputs, COARSE) == first.report["cache_key"]
    assert cache_key(inputs, COARSE.model_copy(update={"weight_torque": 0.02})) != first.report["cache_key"]


def test_virtual_constraints_make_the_curves_the_trajectory(tmp_path: Path, subject1: SubjectSpec,
                                                             ampro3: DeviceSpec) -> None:
    result = optimize(CONFIGS / "subjects" / "subject1.yaml", tmp_path / "vc.yaml", options=COARSE_VC,
                      use_cache=False)
    r = result.report
    assert r["ipopt"]["status"] == "Solve_Succeeded" and r["converged"] is True
    assert r["residuals"]["outputs"] <= 1e-6 and r["residuals"]["output_ends"] <= 1e-6
    assert [st["stage"] for st in r["stages"]] == ["equality"]
    deg = COARSE_VC.bezier_degree
    doms = r["trajectory"]["domains"]
    dyn = build_dynamics(biped_segments(subject1, ampro3).tree)
    phase = result.gait["phase"]
    q_ps, v_ps = np.array(doms["ps"]["q"]), np.array(doms["ps"]["qd"])
    sole = np.array([float(dyn.contact["prosthesis"](q_ps[:, i], np.zeros(NQ))[0][0])
                     for i in range(q_ps.shape[1])])
    span = phase["stance_x_end_m"] - phase["stance_x_start_m"]
    tau_ps = (q_ps[0] - sole - phase["stance_x_start_m"]) / span
    q_hs, v_hs = np.array(doms["hs"]["q"]), np.array(doms["hs"]["qd"])
    tau_hs = np.linspace(0.0, 1.0, q_hs.shape[1])
    t_step = phase["non_stance_duration_s"]
    for joint in ("knee", "ankle"):
        i = IDX[f"prosthesis_{joint}"]
        a_st, a_sw = np.array(result.gait["stance"][joint]), np.array(result.gait["non_stance"][joint])
        # the curves pass through every collocation point (zero fit error by construction)
        assert np.abs(bernstein_basis(deg, tau_ps) @ a_st - q_ps[i]).max() < 1e-6
        assert np.abs(bernstein_basis(deg, tau_hs) @ a_sw - q_hs[i]).max() < 1e-6
        assert r["bezier_fit"]["stance"][joint]["max_rad"] < 1e-6
        # hybrid invariance: the curves' rates at the ends are the trajectory's (the impact's
        # post-impact velocity at the start of each domain)
        hip_rate0 = (v_ps[0, 0] - float((np.array(dyn.contact["prosthesis"](q_ps[:, 0], v_ps[:, 0])[1])
                                         @ v_ps[:, 0])[0])) / span
        assert abs(deg * (a_st[1] - a_st[0]) * hip_rate0 - v_ps[i, 0]) < 1e-5
        assert abs(deg * (a_sw[1] - a_sw[0]) / t_step - v_hs[i, 0]) < 1e-5
        assert abs(deg * (a_sw[-1] - a_sw[-2]) / t_step - v_hs[i, -1]) < 1e-5
        # continuous through both impacts
        assert abs(a_st[-1] - a_sw[0]) < 1e-6 and abs(a_sw[-1] - a_st[0]) < 1e-6


def test_continuation_stages_lower_the_output_error(tmp_path: Path) -> None:
    # The penalty continuation (docs/decisions/gaitopt.md, tried and rejected for the committed
    # gaits): each stage is warm started from the one before and the output error falls as the
    # penalty rises; stopped at the last penalty, its error is what the report gives as fit error.
    opts = COARSE.model_copy(update={"virtual_constraints": True, "continuation": [10.0, 100.0, 1000.0],
                                     "final_equality": False})
    r = optimize(CONFIGS / "subjects" / "subject1.yaml", tmp_path / "cont.yaml", options=opts,
                 use_cache=False).report
    stages = r["stages"]
    assert [st["stage"] for st in stages] == ["post_hoc", "penalty", "penalty", "penalty"]
    assert all(st["status"] == "Solve_Succeeded" for st in stages), [st["status"] for st in stages]
    rms = [st["output_rms_rad"] for st in stages[1:]]
    assert rms[0] > rms[1] > rms[2]
    assert "outputs" in r["residuals"] and r["residuals"]["outputs"] == 0.0  # free in a penalty stage
    worst = max(v["max_rad"] for d in r["bezier_fit"].values() for v in d.values())
    assert abs(worst - stages[-1]["output_max_rad"]) < 1e-6
    assert r["ipopt"]["iterations"] == sum(st["iterations"] for st in stages)


def test_warm_start_begins_at_the_stored_trajectory(coarse: tuple[OptimizeResult, Path, Path],
                                                    tmp_path: Path) -> None:
    """With no iteration allowed, a warm-started run returns its start: the stored trajectory
    (IPOPT only pushes a point that sits on a bound inside it, by its bound_push 1e-2 x
    max(1, |bound|), e.g. 0.07 rad/s off the knee's 7 rad/s); the report
    names the start, and the start is part of the cache key. (A full warm-started run of this
    coarse post-hoc problem left its optimum for another, cost 0.112 against 0.075: the start has
    no multipliers; on the virtual-constraint problems of the third pass it converged in 100 and
    878 iterations.)"""
    first, out, _ = coarse
    warm = optimize(CONFIGS / "subjects" / "subject1.yaml", tmp_path / "warm.yaml",
                    options=COARSE.model_copy(update={"max_iter": 0}), use_cache=False,
                    warm_start=report_path(out))
    r = warm.report
    assert r["ipopt"]["iterations"] == 0
    assert r["warm_start"]["report"] == str(report_path(out))
    assert r["warm_start"]["code_version"] == first.report["code_version"]
    for d in ("ps", "hs"):
        for key in ("q", "qd"):
            stored = np.array(first.report["trajectory"]["domains"][d][key])
            got = np.array(r["trajectory"]["domains"][d][key])
            excess = np.abs(got - stored) - 1e-2 * np.maximum(1.0, np.abs(stored)) - 1e-9
            assert excess.max() <= 0.0, (d, key, np.abs(got - stored).max())
        # most of it unmoved: only points on a bound are pushed
        assert np.count_nonzero(np.array(r["trajectory"]["domains"][d]["q"])
                                != np.array(first.report["trajectory"]["domains"][d]["q"])) < 0.5 * stored.size
    # and a normative-guess run with the same limit is somewhere else entirely
    cold = optimize(CONFIGS / "subjects" / "subject1.yaml", tmp_path / "cold.yaml",
                    options=COARSE.model_copy(update={"max_iter": 0}), use_cache=False)
    q_cold = np.array(cold.report["trajectory"]["domains"]["ps"]["q"])
    assert np.abs(q_cold - np.array(first.report["trajectory"]["domains"]["ps"]["q"])).max() > 0.05
    assert r["cache_key"] != cold.report["cache_key"]


def test_warm_start_with_another_layout_is_refused(coarse: tuple[OptimizeResult, Path, Path],
                                                   tmp_path: Path) -> None:
    _, out, _ = coarse
    with pytest.raises(GaitOptError, match="9 points per domain, this problem has 17"):
        optimize(CONFIGS / "subjects" / "subject1.yaml", tmp_path / "w.yaml",
                 options=COARSE.model_copy(update={"intervals": 8}), use_cache=False, warm_start=report_path(out))
