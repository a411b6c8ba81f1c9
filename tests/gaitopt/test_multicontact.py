"""The four-domain heel-toe problem (framework/gaitopt/multicontact.py): heel and toe contacts
against Pinocchio, the impact map's momentum balance, a coarse solve whose stored trajectory
satisfies every new constraint when checked independently, and the committed multicontact files."""

from __future__ import annotations

import json
from pathlib import Path

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest
import yaml

from framework.config.device import DeviceSpec
from framework.config.loader import load_data_file
from framework.config.subject import SubjectSpec
from framework.gait import Bezier, PiecewiseBezier, StancePhase, load_gait
from framework.gaitopt.body import IDX, NQ, Segments, biped_segments
from framework.gaitopt.command import OptimizeResult, optimize
from framework.gaitopt.dynamics import (
    SIDES,
    BipedDynamics,
    actuation_matrix,
    build_dynamics,
    build_pinocchio_biped,
)
from framework.gaitopt.multicontact import (
    CONTACTS,
    MC_DOMAINS,
    NEXT,
    STRIKE,
    TOE_OFF,
    contact_functions,
    impact_map_contacts,
    points_of,
    refit_report,
    rows,
    stacked,
)
from framework.gaitopt.nlp import GaitOptOptions
from framework.signals import Domain
from plugins.ankle_setpoint_pd import controlled_dorsiflexion_onset
from tests.gaitopt.conftest import CONFIGS

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
SUBJECTS = ("subject1", "subject2")


def test_heel_and_toe_contacts_agree_with_pinocchio(segments: Segments, dynamics: BipedDynamics) -> None:
    model = build_pinocchio_biped(segments.tree)
    data = model.createData()
    funs = contact_functions(dynamics)
    rng = np.random.default_rng(21)
    worst = {"h": 0.0, "J": 0.0, "Jdot_qd": 0.0}
    for _ in range(20):
        q = rng.uniform(-1.5, 1.5, NQ)
        qd = rng.uniform(-4.0, 4.0, NQ)
        pin.computeJointJacobians(model, data, q)
        pin.computeJointJacobiansTimeVariation(model, data, q, qd)
        pin.updateFramePlacements(model, data)
        for side in SIDES:
            for kind in ("heel", "toe"):
                fid = model.getFrameId(f"{side}_{kind}")
                h, jc, jdqd = funs[(side, kind)](q, qd)
                p = data.oMf[fid].translation
                worst["h"] = max(worst["h"], float(np.abs(np.array([p[0], p[2]]) - np.array(h).ravel()).max()))
                j = pin.getFrameJacobian(model, data, fid, LWA)[[0, 2]]
                dj = pin.getFrameJacobianTimeVariation(model, data, fid, LWA)[[0, 2]]
                worst["J"] = max(worst["J"], float(np.abs(j - np.array(jc)).max()))
                worst["Jdot_qd"] = max(worst["Jdot_qd"], float(np.abs(dj @ qd - np.array(jdqd).ravel()).max()))
    assert all(v < 1e-8 for v in worst.values()), worst
    # the heel and the toe of one foot are different points: their Jacobians differ
    q = rng.uniform(-1.0, 1.0, NQ)
    jh = np.array(funs[("prosthesis", "heel")](q, np.zeros(NQ))[1])
    jt = np.array(funs[("prosthesis", "toe")](q, np.zeros(NQ))[1])
    assert np.abs(jh - jt).max() > 0.05


def _momentum_about(model: pin.Model, data: pin.Data, q: np.ndarray, qd: np.ndarray,
                    point: np.ndarray) -> tuple[np.ndarray, float]:
    pin.computeCentroidalMomentum(model, data, q, qd)
    p = np.array(data.hg.linear)
    r = data.com[0] - point
    return np.array([p[0], p[2]]), float(data.hg.angular[1]) + (r[2] * p[0] - r[0] * p[2])


@pytest.mark.parametrize("domain", MC_DOMAINS)
def test_impact_into_each_domain_changes_only_the_constrained_momentum(domain: str, segments: Segments,
                                                                        dynamics: BipedDynamics) -> None:
    """``D (qd+ - qd-) = J^T F``: the generalised momentum D qd is unchanged along every motion the
    new contacts allow (n with J n = 0), and the new contact points are at rest afterwards."""
    contacts = CONTACTS[NEXT[domain]]
    funs = contact_functions(dynamics)
    rng = np.random.default_rng(7)
    for _ in range(5):
        q = rng.uniform(-0.6, 0.6, NQ)
        qd = rng.uniform(-2.0, 2.0, NQ)
        qd_plus, impulse = impact_map_contacts(dynamics, q, qd, contacts)
        j = np.array(ca.evalf(stacked(funs, contacts, ca.DM(q), ca.DM(qd))[1]))
        d = np.array(dynamics.mass_matrix(q))
        assert j.shape[0] == sum(rows(k) for _, k in contacts)
        assert np.abs(j @ qd_plus).max() < 1e-10
        dp = d @ (qd_plus - qd)
        assert np.abs(dp - j.T @ impulse).max() < 1e-9
        null = np.linalg.svd(j)[2][j.shape[0]:].T   # J null = 0
        assert null.shape[1] == NQ - j.shape[0]
        assert np.abs(null.T @ dp).max() < 1e-9 * max(1.0, float(np.abs(d @ qd).max()))
        # and the impact is not trivial: the momentum does change in the constrained directions
        assert np.abs(dp).max() > 1e-2


def test_heel_strike_conserves_angular_momentum_about_the_heel(segments: Segments,
                                                               dynamics: BipedDynamics) -> None:
    """A heel-only impact (the point contact of the heel rocker) against Pinocchio's centroidal
    momentum: linear momentum jumps by the impulse, angular momentum about the heel is conserved."""
    model = build_pinocchio_biped(segments.tree)
    data = model.createData()
    funs = contact_functions(dynamics)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(-0.5, 0.5, NQ)
        qd = rng.uniform(-2.0, 2.0, NQ)
        qd_plus, impulse = impact_map_contacts(dynamics, q, qd, (("prosthesis", "heel"),))
        heel = np.array(funs[("prosthesis", "heel")](q, qd)[0]).ravel()
        point = np.array([heel[0], 0.0, heel[1]])
        p0, l0 = _momentum_about(model, data, q, qd, point)
        p1, l1 = _momentum_about(model, data, q, qd_plus, point)
        assert np.abs(p1 - p0 - impulse).max() < 1e-9
        assert abs(l1 - l0) < 1e-9
        assert np.abs(impulse).max() > 1e-2


#: 4 / 2 intervals, optimality 1e-4 (constraints still 1e-6), started from the committed
#: two-domain optimum: the machinery, not the committed gait (about 40 iterations, a few s).
COARSE = GaitOptOptions(intervals=4, double_support_intervals=2, tol=1e-4, max_iter=500,
                        virtual_constraints=False, contact_model="multicontact")
WARM = CONFIGS / "gaits" / "optimized_subject1.report.json"


@pytest.fixture(scope="module")
def coarse(tmp_path_factory: pytest.TempPathFactory) -> OptimizeResult:
    root = tmp_path_factory.mktemp("gaitmc")
    return optimize(CONFIGS / "subjects" / "subject1.yaml", root / "mc.yaml", options=COARSE,
                    cache_dir=root / "cache", warm_start=WARM)


def test_coarse_multicontact_problem_converges(coarse: OptimizeResult) -> None:
    r = coarse.report
    assert r["ipopt"]["status"] == "Solve_Succeeded"
    assert r["converged"] is True and r["residual_max"] <= 1e-6
    assert r["ipopt"]["iterations"] < COARSE.max_iter
    assert set(r["residuals"]) >= {"dynamics", "contact", "collocation", "toe_off", "ground", "strike",
                                   "impact", "impact_impulse", "liftoff", "periodicity", "continuity"}
    assert r["warm_start"]["report"] == str(WARM)


def test_new_domains_constraints_hold_at_the_solution(coarse: OptimizeResult, subject1: SubjectSpec,
                                                      ampro3: DeviceSpec) -> None:
    """Recomputed from the stored trajectory with the model, not read from the solver."""
    traj = coarse.report["trajectory"]
    dyn = build_dynamics(biped_segments(subject1, ampro3, armature=True).tree)
    funs = contact_functions(dyn)
    names = dyn.frame_names
    mu = coarse.report["terrain"]["friction"]
    b = actuation_matrix()
    wn = dyn.tree.total_mass_kg * 9.81  # body weight: the scale of the residual checks
    for d in MC_DOMAINS:
        dom = traj["domains"][d]
        assert [tuple(c) for c in dom["contacts"]] == list(CONTACTS[d])
        q, v, a = (np.array(dom[k]) for k in ("q", "qd", "qdd"))
        u, lam = np.array(dom["torque_nm"]), np.array(dom["ground_wrench"])
        held = {p for c in CONTACTS[d] for p in points_of(c)}
        for i in range(q.shape[1]):
            pts = np.array(dyn.points(q[:, i]))
            # every held point is on the ground at the knots (midpoints drift by the collocation error)
            for side, kind in held:
                z = pts[1, names.index(f"{side}_{kind}")]
                assert abs(z) < (1e-6 if i % 2 == 0 else 5e-3), (d, i, side, kind, z)
            for side in SIDES:
                for kind in ("heel", "toe"):
                    if (side, kind) not in held:
                        assert pts[1, names.index(f"{side}_{kind}")] > -1e-6, (d, i, side, kind)
            # dynamics with the domain's contact Jacobian
            j = np.array(ca.evalf(stacked(funs, CONTACTS[d], ca.DM(q[:, i]), ca.DM(v[:, i]))[1]))
            res = (np.array(dyn.mass_matrix(q[:, i])) @ a[:, i] + np.array(dyn.bias(q[:, i], v[:, i])).ravel()
                   - b @ u[:, i] - j.T @ lam[:, i])
            assert np.abs(res).max() / wn < 1e-6, (d, i)
        r = 0
        for side, kind in CONTACTS[d]:
            fx, fz = lam[r], lam[r + 1]
            assert fz.min() > -1e-6 * wn and np.all(np.abs(fx) <= mu * fz + 1e-6 * wn), (d, side, kind)
            if TOE_OFF.get(d) == (side, kind):
                assert abs(fz[-1]) < 1e-6 * wn and abs(fx[-1]) < 1e-6 * wn  # the toe-off guard
            r += rows(kind)
        # the event: the striking point on the ground at the end, then the impact map
        side, kind = STRIKE[d]
        assert abs(float(np.array(dyn.points(q[:, -1]))[1, names.index(f"{side}_{kind}")])) < 1e-6
        imp = traj["impacts"][d]
        qd_plus, impulse = impact_map_contacts(dyn, q[:, -1], v[:, -1], CONTACTS[NEXT[d]])
        assert np.abs(qd_plus - np.array(imp["qd_plus"])).max() < 1e-5, d
        assert np.abs(impulse - np.array(imp["impulse"])).max() < 1e-5 * wn, d
    # periodicity one stride on, at the subject's speed
    q_ph, q_hs = np.array(traj["domains"]["ph"]["q"]), np.array(traj["domains"]["hs"]["q"])
    stride = subject1.walking_speed_m_s * 2.0 * 60.0 / subject1.cadence_steps_min
    assert abs(q_hs[0, -1] - q_ph[0, 0] - stride) < 1e-6
    assert np.abs(q_hs[1:, -1] - q_ph[1:, 0]).max() < 1e-6
    # the prosthesis foot pitches in the heel rocker and the toe roll, and is flat between
    pitch = {d: np.array(traj["domains"][d]["q"])[2] - np.array(traj["domains"][d]["q"])[IDX["residual_hip"]]
             + np.array(traj["domains"][d]["q"])[IDX["prosthesis_knee"]]
             - np.array(traj["domains"][d]["q"])[IDX["prosthesis_ankle"]] for d in ("ph", "ps", "pt")}
    assert np.abs(pitch["ps"]).max() < 1e-5
    assert np.abs(pitch["ph"][0]) > 1e-3 and np.abs(pitch["pt"][-1]) > 1e-3


def _mc_files(subject: str) -> tuple[Path, dict, dict]:
    path = CONFIGS / "gaits" / f"optimized_{subject}_multicontact.yaml"
    return path, yaml.safe_load(path.read_text()), json.loads(path.with_suffix(".report.json").read_text())


@pytest.mark.parametrize("subject", SUBJECTS)
def test_committed_multicontact_gait_loads_converged_and_in_the_soft_range(subject: str, ampro3: DeviceSpec) -> None:
    path, gait, report = _mc_files(subject)
    assert report["ipopt"]["status"] == "Solve_Succeeded" and report["converged"] is True
    assert report["residual_max"] <= 1e-6
    assert report["options"]["contact_model"] == "multicontact"
    loaded = load_gait(path)
    for domain, key in ((Domain.STANCE, "stance"), (Domain.NON_STANCE, "non_stance")):
        for joint in ("knee", "ankle"):
            assert np.array_equal(loaded.curve(domain, joint).alpha, np.array(gait[key][joint]))
    margin = report["options"]["joint_limit_margin_rad"]
    tau = np.linspace(0.0, 1.0, 2001)
    for joint in ("knee", "ankle"):
        spec = getattr(ampro3.joints, joint)
        for key in ("stance", "non_stance"):
            y = Bezier(gait[key][joint]).values(tau)
            assert y.min() >= spec.position_min_rad + margin - 2e-3, (joint, key, y.min())
            assert y.max() <= spec.position_max_rad - margin + 2e-3, (joint, key, y.max())
    # stance : swing is the normative 60 : 40 and the stance ankle has a loading response, so main's
    # default (quasi-stiffness) ankle law accepts the file
    ph = loaded.phase
    assert abs(ph.stance_duration_s / (ph.stance_duration_s + ph.non_stance_duration_s) - 0.6) < 1e-9
    onset_tau, _ = controlled_dorsiflexion_onset(loaded)
    assert onset_tau > 0.0


@pytest.mark.parametrize("subject", SUBJECTS)
def test_committed_multicontact_phase_runs_through_the_three_stance_sub_domains(subject: str,
                                                                                ampro3: DeviceSpec) -> None:
    """The controller's StancePhase over the stored ph, ps, pt trajectory: 0 -> 1, increasing, and
    the sub-domain boundaries the report states."""
    path, _, report = _mc_files(subject)
    loaded = load_gait(path)
    spec = load_data_file("subjects", subject, SubjectSpec, CONFIGS)
    dyn = build_dynamics(biped_segments(spec, ampro3).tree)
    names = dyn.frame_names
    phase = StancePhase(loaded.phase)
    taus: list[float] = []
    ends: list[int] = []
    for d in ("ph", "ps", "pt"):
        q = np.array(report["trajectory"]["domains"][d]["q"])
        for i in range(q.shape[1]):
            p = np.array(dyn.points(q[:, i]))
            sos = p[0, names.index("socket")] - p[0, names.index("prosthesis_sole")]
            pitch = q[IDX["torso_pitch"], i] - q[IDX["residual_hip"], i]
            taus.append((phase.coordinate(sos, pitch) - loaded.phase.stance_x_start_m) / loaded.phase.span_m)
        ends.append(len(taus) - 1)
    tau = np.array(taus)
    assert abs(tau[0]) < 1e-9 and abs(tau[-1] - 1.0) < 1e-9
    assert np.all(np.diff(tau) >= -1e-12)
    at = report["stance_sub_domains"]["tau_at"]
    assert abs(tau[ends[0]] - at["foot_flat"]) < 1e-9 and abs(tau[ends[1]] - at["human_heel_strike"]) < 1e-9
    assert 0.05 < at["foot_flat"] < at["human_heel_strike"] < 0.95


def test_cli_names_what_is_wrong_with_a_multicontact_request(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from framework.cli import app

    runner = CliRunner()
    out = tmp_path / "x.yaml"
    subject = str(CONFIGS / "subjects" / "subject1.yaml")
    result = runner.invoke(app, ["gait", "optimize", subject, "--out", str(out), "--contact", "heel"])
    assert result.exit_code == 2 and "flat_foot or multicontact" in result.output
    not_a_report = tmp_path / "r.json"
    not_a_report.write_text("{}")
    result = runner.invoke(app, ["gait", "optimize", subject, "--out", str(out), "--contact", "multicontact",
                                 "--warm-start", str(not_a_report)])
    assert result.exit_code == 2 and "not a two-domain gait optimisation report" in result.output
    assert not out.exists()


def test_coarse_multicontact_problem_converges_from_the_normative_guess(tmp_path: Path) -> None:
    """No warm start: the data's angles per domain (about 70 iterations, a few s)."""
    result = optimize(CONFIGS / "subjects" / "subject1.yaml", tmp_path / "mc.yaml", options=COARSE,
                      cache_dir=tmp_path / "cache")
    r = result.report
    assert r["warm_start"] is None
    assert r["ipopt"]["status"] == "Solve_Succeeded" and r["converged"] is True
    assert r["residual_max"] <= 1e-6
    # the same problem as the warm-started coarse run: a cost of the same size
    assert 0.0 < r["cost_terms"]["total"] < 0.1


def _exact_files(subject: str) -> tuple[Path, dict, dict]:
    path = CONFIGS / "gaits" / f"optimized_{subject}_exact_multicontact.yaml"
    return path, yaml.safe_load(path.read_text()), json.loads(path.with_suffix(".report.json").read_text())


@pytest.mark.parametrize("subject", SUBJECTS)
def test_exact_multicontact_gait_loads_in_pieces_and_in_the_soft_range(subject: str, ampro3: DeviceSpec) -> None:
    """The piecewise-stance file (the same optimum as the committed one, gaitopt.md "exact
    stance curves"): its stance loads as one piece per sub-domain, its swing as the committed
    file's, and every curve stays in the soft range at 2001 points."""
    path, gait, report = _exact_files(subject)
    _, committed, committed_report = _mc_files(subject)
    assert report["trajectory"] == committed_report["trajectory"]  # the same optimum, no solve
    loaded = load_gait(path)
    for joint in ("knee", "ankle"):
        stance = loaded.curve(Domain.STANCE, joint)
        assert isinstance(stance, PiecewiseBezier)
        assert stance.breaks == gait["stance"][joint]["breaks"] and len(stance.pieces) == 3
        for piece, coeffs in zip(stance.pieces, gait["stance"][joint]["pieces"], strict=True):
            assert np.array_equal(piece.alpha, np.array(coeffs))
        assert gait["non_stance"][joint] == committed["non_stance"][joint]
    margin = report["options"]["joint_limit_margin_rad"]
    tau = np.linspace(0.0, 1.0, 2001)
    for joint in ("knee", "ankle"):
        spec = getattr(ampro3.joints, joint)
        for domain in (Domain.STANCE, Domain.NON_STANCE):
            y = loaded.curve(domain, joint).values(tau)
            # the stance pieces follow the optimum, which rides the ankle bound just after the
            # human heel strike: its own Hermite interpolant reaches 0.3208 between points,
            # subject 1's piece 0.3242 (gaitopt.md); still 0.026 rad inside the stop
            tol = 5e-3 if domain == Domain.STANCE else 2e-3
            assert y.min() >= spec.position_min_rad + margin - tol, (joint, domain.name, y.min())
            assert y.max() <= spec.position_max_rad - margin + tol, (joint, domain.name, y.max())
    onset_tau, _ = controlled_dorsiflexion_onset(loaded)
    assert onset_tau > 0.0  # the default ankle law accepts it


@pytest.mark.parametrize("subject", SUBJECTS)
def test_exact_stance_pieces_fit_the_optimum_and_refit_reproduces_both_files(subject: str,
                                                                             tmp_path: Path) -> None:
    """Breaks at the report's foot flat and human heel strike; the fit error a fifth of the
    single curve's at most; refitting the stored optimum gives the exact file again, and with
    ``stance_pieces=False`` the committed single-curve file, coefficient for coefficient."""
    path, gait, report = _exact_files(subject)
    _, committed, committed_report = _mc_files(subject)
    at = report["stance_sub_domains"]["tau_at"]
    for joint in ("knee", "ankle"):
        assert gait["stance"][joint]["breaks"] == [round(at["foot_flat"], 12), round(at["human_heel_strike"], 12)]
        new, old = report["bezier_fit"]["stance"][joint], report["bezier_fit_single_stance_curve"][joint]
        assert new["max_rad"] < 0.02 and new["rms_rad"] < 0.2 * old["rms_rad"]
        for k, v in committed_report["bezier_fit"]["stance"][joint].items():
            assert old[k] == pytest.approx(v, rel=1e-12)  # the same fit (last-bit summation order)
    again, _ = refit_report(path.with_suffix(".report.json"), tmp_path / path.name)
    assert again["stance"] == gait["stance"] and again["non_stance"] == gait["non_stance"]
    single, _ = refit_report(path.with_suffix(".report.json"), tmp_path / "single.yaml", stance_pieces=False)
    assert single["stance"] == committed["stance"] and single["non_stance"] == committed["non_stance"]
    assert isinstance(load_gait(tmp_path / "single.yaml").curve(Domain.STANCE, "knee"), Bezier)
