"""The bipedal human (``sim.human.type: biped``, hal/sim/biped_human.py, docs/decisions/biped.md).

Its body is the gaitopt PlanarTree minus the prosthesis subtree (mass matrix and bias against the
CasADi dynamics of the same tree), the liner coupling is action = reaction (free flight: the
pair's momentum changes by gravity alone), a passive body conserves energy without the liner's
damping and loses it with it, a body holding its pose on its foot and the pinned socket settles
with the forces in balance, runs are bit-for-bit repeatable, a protocol row can select the
human, and the walk is asserted for what it achieves (docs/decisions/biped.md has the numbers).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
import yaml

from framework.config.loader import load_config
from framework.gaitopt.body import biped_segments
from framework.gaitopt.dynamics import build_dynamics
from framework.loop import ControlLoop
from framework.trial.executors import job_config_data, run_job, trial_fingerprint
from framework.trial.protocol import TrialJob, load_protocol
from hal.sim.biped_human import NH, PROSTHESIS_BODIES, BipedConfig, BipedHuman
from hal.sim.human import GRAVITY, HumanConfigError
from hal.sim.world import SimWorld
from tests.conftest import REPO

CONFIG = REPO / "configs/sim_biped_rubber_floor.yaml"


def _world(overrides: list[str] | None = None) -> SimWorld:
    return SimWorld.from_config(load_config(CONFIG, overrides or []))


def _human(world: SimWorld, **params: Any) -> BipedHuman:
    """A second biped human on ``world``'s context (the world's own one stays unused)."""
    return BipedHuman(BipedConfig.model_validate(params), world.human.ctx)


def _mass(model: pin.Model, q: np.ndarray) -> np.ndarray:
    data = model.createData()
    m = pin.crba(model, data, q)
    return np.asarray(np.triu(m) + np.triu(m, 1).T)


def test_body_is_the_planar_tree_without_the_prosthesis() -> None:
    world = _world()
    human = world.human
    assert isinstance(human, BipedHuman)
    body = human.body
    full = biped_segments(world.human.ctx.subject, world.human.ctx.device).tree
    # The same tree with the prosthesis bodies taken off: its first seven coordinates are the
    # human's, and the prosthesis joints carry nothing.
    bare = dataclasses.replace(full, bodies=tuple((j, b) for j, b in full.bodies
                                                  if b.name not in PROSTHESIS_BODIES))
    dyn = build_dynamics(bare)
    assert body.mass_kg == pytest.approx(bare.total_mass_kg, abs=1e-12)
    assert body.mass_kg + sum(b.mass_kg for _, b in full.bodies if b.name in PROSTHESIS_BODIES) \
        == pytest.approx(full.total_mass_kg, abs=1e-12)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q9 = rng.uniform(-1.0, 1.0, 9)
        qd9 = rng.uniform(-2.0, 2.0, 9)
        mass = _mass(body.model, q9[:NH])
        ref = np.asarray(dyn.mass_matrix(q9))
        assert np.abs(mass - ref[:NH, :NH]).max() < 1e-8
        assert np.abs(ref[NH:, :]).max() < 1e-12   # prosthesis joints: no mass on the human side
        bias = pin.rnea(body.model, body.model.createData(), q9[:NH], qd9[:NH], np.zeros(NH))
        assert np.abs(bias - np.asarray(dyn.bias(q9, qd9)).ravel()[:NH]).max() < 1e-8


def test_coupling_is_action_equals_reaction_in_free_flight() -> None:
    """Lifted 1 m clear of the ground, controller off: the socket wrench on the prosthesis is
    minus the force on the body at the socket, and the pair's momentum changes only by gravity."""
    world = _world(["sim.human.params.controller.enabled=false", "sim.model_perturbation=0.0"])
    human = world.human
    assert isinstance(human, BipedHuman)
    plant = world.plant
    q, qd = plant.q.copy(), plant.qd.copy()
    q[1] += 1.0
    qd[3] += 3.0   # the prosthesis knee kicks: the liner has to carry it
    plant.set_state(q, qd)
    human.body.q[1] += 1.0

    def momentum() -> np.ndarray:
        body = human.body
        p_body = (_mass(body.model, body.q) @ body.v)[:2]
        plant._arm[:] = plant.armature_base
        p_plant = (_mass(plant.model, plant.q) @ plant.qd)[:2]
        return np.asarray(p_body + p_plant)

    p0 = momentum()
    span = 0.3
    peak = 0.0
    for k in range(30):
        world.advance(span * (k + 1) / 30)
        peak = max(peak, float(np.abs(human.coupling).max()))
    assert world.plant.contact.fz == 0.0 and human.body.fz == 0.0
    assert peak > 20.0           # the liner works in flight
    # the body feels minus the prosthesis' socket force (socket-frame Jacobian: x, z rows)
    np.testing.assert_allclose(human.coupling_tau[:2], -human.coupling[:2], rtol=0, atol=1e-9)
    dp = momentum() - p0
    # the body is integrated up to the last wrench call (one plant step behind the plant)
    assert human._t is not None and span - human._t == pytest.approx(1.0 / 2000.0)
    impulse = (human.body.mass_kg * human._t + plant.mass_kg * span) * GRAVITY   # ~185 N s
    assert abs(dp[0]) < 1e-4 * impulse, dp
    assert abs(dp[1] + impulse) < 1e-4 * impulse, dp


def _energy(human: BipedHuman, q_socket: np.ndarray) -> tuple[float, float]:
    """(total, kinetic): the body's kinetic + potential energy plus the liner spring's."""
    body = human.body
    body.update()
    kinetic, potential = body.kinetic_potential()
    xs, zs, ps, *_ = body.socket_state()
    e = np.array([xs, zs, ps]) - q_socket
    return kinetic + potential + 0.5 * float(human.k @ (e * e)), kinetic


@pytest.mark.parametrize("damping", [0.0, 0.35])
def test_passive_body_on_a_pinned_socket_keeps_or_loses_energy(damping: float) -> None:
    """Controller off, socket held fixed, foot clear of the ground: the limp body swings on the
    liner (its torso tips over the hip). Without the liner's damping its energy (with the liner
    spring's) stays within 1 % of the kinetic energy it reaches (semi-implicit Euler: bounded,
    no drift); with it, it only falls."""
    world = _world()
    human = _human(world, controller={"enabled": False}, interface={"damping_ratio": damping})
    q, qd = human.initial_state()
    human.body.q[1] += 0.3
    human.body.update()
    q_socket = np.array(human.body.socket_state()[:3])
    q[:3] = q_socket
    qd[:] = 0.0
    out = np.zeros(3)
    dt = 1.0 / 2000.0
    rows = []
    for k in range(2000):   # 1 s
        human.wrench(k * dt, q, qd, 0.0, out)
        if k % 20 == 0:
            rows.append(_energy(human, q_socket))
    e, kinetic = np.array(rows).T
    assert human.body.fz == 0.0
    peak = float(kinetic.max())
    assert peak > 20.0    # it did move
    if damping == 0.0:
        drift = float(np.abs(e - e[0]).max())
        assert drift < 0.01 * peak, (drift, peak)
    else:
        assert np.all(np.diff(e) < 1e-3 * peak), np.diff(e).max()
        assert e[-1] < e[0] - 1.0


def test_body_holding_its_pose_on_its_foot_and_the_socket_settles_in_force_balance() -> None:
    """At the human heel strike of the gait (both feet down), socket pinned, every joint held:
    the body comes to rest and the ground and the socket carry its weight between them."""
    world = _world()
    human = _human(world, controller={"hold_pose": True}, start_phase=0.999)
    q, qd = human.initial_state()
    qd[:] = 0.0
    human.body.v[:] = 0.0
    out = np.zeros(3)
    dt = 1.0 / 2000.0
    for k in range(4000):   # 2 s
        human.wrench(k * dt, q, qd, 0.0, out)
    weight = human.body.mass_kg * GRAVITY
    assert float(np.abs(human.body.v).max()) < 5e-3   # at rest: mm/s, mrad/s
    assert human.body.fz > 0.2 * weight          # the foot carries a share
    # vertical: ground on the foot + the prosthesis on the body (minus the wrench on it) = weight
    assert abs(human.body.fz - out[1] - weight) < 0.005 * weight
    fx = float(human.body.forces[:, 0].sum())
    assert abs(fx - out[0]) < 0.005 * weight      # horizontal: friction against the socket


def test_swing_foot_inverse_kinematics_returns_the_gait_at_the_gait() -> None:
    """At the gait's own pose (flat floor, no roughness), placing the swing ankle where the
    gait has it gives back the gait's swing hip, knee and ankle; likewise the residual hip
    that places the prosthesis ankle for the gait's prosthesis knee."""
    world = _world()
    human = world.human
    assert isinstance(human, BipedHuman)
    ctrl, body = human.controller, human.body
    body.ground.rough[:] = 0.0
    for s in (0.2, 0.5, 0.8):
        q = human.domains["ps"].at(s)[0]
        body.q[:] = q[:NH]
        body.update()
        np.testing.assert_allclose(ctrl.swing_ik(s, 0.0), q[3:6], atol=1e-6)
        q = human.domains["hs"].at(s)[0]
        body.q[:] = q[:NH]
        body.update()
        assert ctrl.prosthesis_swing_ik(s, float(q[7])) == pytest.approx(float(q[6]), abs=1e-6)


def _prosthesis_dx(phi: float, knee: float, l1: float, l2: float) -> float:
    """The prosthesis ankle forward of the hip for thigh pitch ``phi`` and knee ``knee``."""
    return float(-l1 * np.sin(phi) - l2 * np.sin(phi + knee))


def test_capture_shift_moves_both_swing_ankles_by_exactly_the_shift() -> None:
    """The capture-point law's correction is a forward shift of the swing ankle: the IK's
    joints put the intact ankle (forward kinematics of the body) and the prosthesis ankle
    (the device geometry) ``shift`` further forward of the hip than the gait's."""
    world = _world()
    human = world.human
    assert isinstance(human, BipedHuman)
    ctrl, body = human.controller, human.body
    body.ground.rough[:] = 0.0
    for s in (0.3, 0.7):
        q = human.domains["ps"].at(s)[0]
        body.q[:] = q[:NH]
        body.update()
        base = body.ankle_x()[0] - float(body.q[0])
        for shift in (-0.08, 0.05):
            body.q[:] = q[:NH]
            body.q[3:6] = ctrl.swing_ik(s, 0.0, shift)
            body.update()
            assert body.ankle_x()[0] - float(body.q[0]) - base == pytest.approx(shift, abs=1e-6)
        q = human.domains["hs"].at(s)[0]
        body.q[:] = q[:NH]
        body.update()
        knee = float(q[7])
        ls, lk = ctrl.residual_length + ctrl.socket_length, ctrl.prosthesis_shank_length

        torso = float(q[2])
        base = _prosthesis_dx(torso - ctrl.prosthesis_swing_ik(s, knee), knee, ls, lk)
        for shift in (-0.08, 0.05):
            phi = torso - ctrl.prosthesis_swing_ik(s, knee, shift)   # thigh pitch
            assert _prosthesis_dx(phi, knee, ls, lk) - base == pytest.approx(shift, abs=1e-6)


def _gait_torques(human: BipedHuman, knee_excess: float) -> np.ndarray:
    """The controller's torques at the gait's prosthesis-stance pose (phase 0.5, prosthesis
    loaded, intact foot unloaded) with the prosthesis knee ``knee_excess`` beyond the gait's."""
    dom = human.domains["ps"]
    q, qd, _ = dom.at(0.5)
    body = human.body
    body.q[:], body.v[:] = q[:NH], qd[:NH]
    body.update()
    ankles = {"human": body.ankle_x(), "prosthesis": human._gait_prosthesis_ankle(q, qd)}
    body.q[:], body.v[:] = q[:NH], qd[:NH]
    body.update()
    return human.controller.torques("ps", 0.5, {"human": False, "prosthesis": True}, ankles, 5e-4,
                                    float(q[7]) + knee_excess).copy()


def test_hip_extension_against_a_flexed_knee_is_the_scripted_humans_law() -> None:
    """Prosthesis stance, knee flexed beyond the gait's: the residual hip adds an extension
    (negative) moment of 400 N m/rad of the excess over the 0.12 rad tolerance, at most 1 N m/kg;
    nothing within the tolerance, and nothing with the switch off."""
    world = _world()
    on = _human(world, controller={"hip_extension_nm_per_rad": 400.0})
    off = _human(world, controller={"hip_extension_nm_per_rad": 0.0})
    assert BipedConfig().controller.hip_extension_nm_per_rad == 400.0   # the default since biped4
    mass = world.human.ctx.subject.mass_kg
    for excess, extra in ((0.0, 0.0), (0.1, 0.0), (0.2, 400.0 * 0.08), (1.0, 1.0 * mass)):
        u_on, u_off = _gait_torques(on, excess), _gait_torques(off, excess)
        np.testing.assert_allclose(u_on[:3], u_off[:3], atol=1e-9)
        assert u_on[3] - u_off[3] == pytest.approx(-extra, abs=1e-9), excess


def test_wait_for_knee_holds_the_phase_while_the_prosthesis_knee_lags() -> None:
    """Human stance, prosthesis unloaded: with its knee flexed beyond the gait's by more than the
    tolerance the human's phase does not advance; with it at the gait's it does."""
    world = _world()
    for lag, held in ((0.5, True), (0.0, False)):
        human = _human(world, controller={"wait_for_knee": True})
        dom = human.domains["hs"]
        q, qd, _ = dom.at(0.5)
        human.body.q[:], human.body.v[:] = q[:NH], qd[:NH]
        human.body.update()
        human.domain, human._s, human._prosthesis_fz = "hs", 0.4, 0.0
        human._prosthesis_knee = float(q[7]) + lag
        human._update_phase()
        assert human.controller.held is held
        if held:
            assert human._s == 0.4
        else:
            assert human._s == pytest.approx(0.5, abs=0.02)


@pytest.mark.parametrize("speed_error", [0.0, 0.2])
def test_stance_qp_holds_the_body_on_its_foot_within_the_friction_cone(speed_error: float) -> None:
    """The whole-body QP at the gait's mid human stance, foot flat (all sole points in contact),
    no socket load: its ground forces carry the body's weight and the bias of its motion,
    within the friction cone; asked for more forward speed it pushes forward (toward the
    task's a_x = w dv, w = 2 pi 2 Hz), asked for none it does not accelerate the hip."""
    world = _world(["sim.human.params.controller.wbc=true"])   # off by default since biped3
    human = world.human
    assert isinstance(human, BipedHuman) and human.wbc is not None
    qp, body = human.wbc, human.body
    q = human.domains["hs"].at(0.5)[0]
    body.q[:], body.v[:] = q[:NH], 0.0
    body.update()
    targets = {"torso": float(q[2]), "torso_rate": 0.0, "height": float(q[1]), "height_rate": 0.0,
               "speed": speed_error}
    tau = qp.solve(body.data, body.q, body.v, np.zeros(NH), np.ones(4, dtype=bool), targets,
                   q[3:6], np.zeros(3), 0.0)
    assert tau is not None
    x = qp.last_x
    a, f = x[:NH], x[NH + 4:].reshape(4, 2)
    assert np.all(np.abs(tau) <= qp.limit + 1e-9)
    assert abs(tau[3]) < 1e-9                                # the residual hip as handed in
    assert np.all(f[:, 1] >= -1e-9)
    assert np.all(np.abs(f[:, 0]) <= qp.mu * f[:, 1] + 1e-6)
    weight = body.mass_kg * GRAVITY
    # vertical momentum: sum f_z = weight + m a_z(com); the body starts at rest with the
    # height at its target, so a_z of the hip is ~0 and f_z carries the weight
    assert abs(a[1]) < 0.05
    assert float(f[:, 1].sum()) == pytest.approx(weight, rel=0.05)
    if speed_error == 0.0:
        assert abs(a[0]) < 0.05
    else:
        # forward, but short of w dv (2.5 m/s^2): that needs the centre of pressure ~0.22 m
        # behind the hip (a z / g), past the heel, so the unilateral sole forces and the
        # torso and height tasks (heavier) bound it (measured 1.0 m/s^2)
        assert 0.2 * qp.w * speed_error < a[0] <= qp.w * speed_error
        assert float(f[:, 0].sum()) > 0.2 * body.mass_kg * qp.w * speed_error   # it pushes forward


def _run(seconds: float, overrides: list[str] | None = None) -> tuple[ControlLoop, SimWorld, list[str]]:
    config = load_config(CONFIG, [f"duration_s={seconds}", *(overrides or [])])
    loop = ControlLoop.from_config(config, telemetry=False)
    world = loop.services.get("sim").world  # type: ignore[union-attr]
    falls: list[str] = []
    loop.services.start()
    loop.hal.start()
    try:
        for i in range(round(seconds / loop.dt)):
            keep = loop.tick(i, i * loop.dt, 0.0)
            falls += [e["detail"] for e in loop.events if e["kind"] == "fall"]
            if not keep or falls:
                break
    finally:
        loop.hal.stop()
        loop.services.stop()
    return loop, world, falls


def test_a_diverged_body_is_a_fall_not_a_stopped_loop() -> None:
    """A non-finite body state (here injected) is recorded as the human's fall, with the body
    held at its last state made finite, so the socket wrench stays finite (before, the
    step raised and every later tick failed as a stage error); the fall ends the trial."""
    config = load_config(CONFIG, ["duration_s=1"])
    loop = ControlLoop.from_config(config, telemetry=False)
    world = loop.services.get("sim").world  # type: ignore[union-attr]
    human = world.human
    assert isinstance(human, BipedHuman)
    falls: list[str] = []
    loop.services.start()
    loop.hal.start()
    try:
        ticks = 0
        for i in range(60):
            if i == 20:
                human.body.v[3] = math.nan
            keep = loop.tick(i, i * loop.dt, 0.0)
            ticks += 1
            falls += [e["detail"] for e in loop.events if e["kind"] == "fall"]
            if not keep:
                break
    finally:
        loop.hal.stop()
        loop.services.stop()
    assert ticks == 21 and len(falls) == 1 and "diverged (non-finite" in falls[0], (ticks, falls)
    assert np.all(np.isfinite(human.coupling)) and np.all(np.isfinite(human.body.q))
    assert np.all(np.isfinite(human.body.v))


def test_same_seed_same_bits() -> None:
    runs = []
    for _ in range(2):
        _, world, _ = _run(1.0)
        human = world.human
        assert isinstance(human, BipedHuman)
        runs.append((world.plant.state.copy(), human.body.q.copy(), human.body.v.copy(), human.coupling.copy()))
    for a, b in zip(runs[0], runs[1], strict=True):
        assert a.tobytes() == b.tobytes()


def test_bad_gait_report_is_named() -> None:
    world = _world()
    with pytest.raises(HumanConfigError, match="no gait report 'nope'"):
        _human(world, gait_report="nope")


@pytest.mark.parametrize(("edit", "words"), [
    (lambda d: d["domains"]["ps"].pop("qd"), "domain ps: missing or malformed field"),
    (lambda d: d["domains"]["hs"].update(stance_foot="prosthesis"), "stance_foot is 'prosthesis', expected 'human'"),
    (lambda d: d["domains"]["ps"]["t_s"].__setitem__(3, d["domains"]["ps"]["t_s"][2]), "strictly increasing"),
    (lambda d: d["domains"]["hs"]["q"].pop(), "q has shape (8, 41), expected (9, 41)"),
    (lambda d: d["domains"]["ps"]["torque_nm"][0].__setitem__(5, float("nan")), "torque_nm holds non-finite"),
    (lambda d: d["coordinates"].reverse(), "are not the biped's"),
])
def test_a_malformed_gait_report_names_what_is_wrong(tmp_path: Path, edit: Any, words: str) -> None:
    report = json.loads((REPO / "configs/gaits/optimized_subject1.report.json").read_text())
    edit(report["trajectory"])
    path = tmp_path / "edited.report.json"
    path.write_text(json.dumps(report))
    world = _world()
    with pytest.raises(HumanConfigError, match=re.escape(words)):
        _human(world, gait_report=str(path))


def test_protocol_row_selects_the_biped_human(tmp_path: Path) -> None:
    protocol = load_protocol(REPO / "configs/protocols/future_work.yaml")
    biped = TrialJob("rubber_floor", "subject1", "id_clf_qp_biped", 0)
    scripted = TrialJob("rubber_floor", "subject1", "id_clf_qp_optimized", 0)
    data = job_config_data(protocol, biped, "t")
    assert data["sim"]["human"] == {"type": "biped", "params": {"gait_report": "optimized_subject1_second_pass"}}
    assert "human" not in job_config_data(protocol, scripted, "t")["sim"]
    assert trial_fingerprint(protocol, biped) != trial_fingerprint(protocol, scripted)
    out = tmp_path / "job.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    config = load_config(out)
    assert config.sim.human.type == "biped"


def test_evaluation_runs_the_biped_row_and_records_its_fall(tmp_path: Path) -> None:
    """Table C's biped job through the evaluation's own runner: it runs, and the fall is
    recorded as a fall (docs/decisions/biped.md, "Fourth step": the job's seed 1 falls at
    1.75 s, hip down; seeds 0 and 2 at 2.45 s)."""
    protocol = load_protocol(REPO / "configs/protocols/future_work.yaml")
    outcome = run_job(protocol, TrialJob("rubber_floor", "subject1", "id_clf_qp_biped", 1), str(tmp_path))
    assert outcome.error == ""
    assert outcome.falls == 1 and outcome.stop_reason.startswith("fall: ")
    assert "biped human hip" in outcome.stop_reason
    assert 1.0 < outcome.sim_s < 3.0


#: Measured (docs/decisions/biped.md): the biped human walks this far on the rubber floor with
#: the force-sensing knee QP before it falls. The test holds what it achieves, not a claim.
WALK_S = 10.0


def test_biped_walk_what_it_achieves() -> None:
    _, world, falls = _run(WALK_S)
    human = world.human
    assert isinstance(human, BipedHuman)
    t_end = world.t
    # what it does today (docs/decisions/biped.md, "Fourth step"; the default adopted there:
    # joint PDs, no feedforward, the weight transfer held through the loading response, the
    # trailing leg on pre-swing gains after it, the gait's push-off, the residual hip's
    # extension against a flexed prosthesis knee). On the pinned numerics (framework/_numerics.py,
    # session 23) seed 1 falls at 8.23 s after five strides, 35 human strikes, 4.2 m (seeds 2, 3:
    # 6.89 s and 17.42 s); on the AVX-512 machine's bits it walked the 10 s (fall at 27.7 s):
    # how long it walks is chaotic to the last bit, so the bounds leave room
    assert t_end >= 6.0, (t_end, falls)
    assert all("biped human hip" in f for f in falls), falls
    assert human.strides >= 4, (human.strides, t_end, falls)
    assert len(human.stride_t) == human.strides and human.stride_t == sorted(human.stride_t)
    assert 1.0 < human.stride_t[0] < human.stride_t[-1] < t_end
    assert human.human_strikes >= 20
    assert human.body.q[0] > 3.0      # it went forward of where it started (x = -0.13 m)
    assert human.wbc is None          # the stance QP is off by default (biped3)


#: Walking, not standing (docs/decisions/biped.md): at least half the gait's speed on average
#: and a stride at least every 2 gait strides.
GAIT_SPEED_M_S = 0.73
GAIT_STRIDE_S = 1.43


@pytest.mark.xfail(strict=True, reason=(
    "on the pinned numerics seed 1 falls at 8.23 s (seeds 2, 3: 6.89, 17.42 s); it walked the 10 s "
    "only on the AVX-512 machine's bits (docs/decisions/biped.md, 'Session 23')"))
def test_biped_walks_ten_seconds_without_a_fall() -> None:
    """No fall in 10 s, at least half the gait's speed, a stride at least every two gait strides
    (seed 1). A strict xfail until biped4 (docs/decisions/biped.md, "Fourth step"), passing from
    biped4 to session 22 on an AVX-512 machine's bits, a strict xfail again on the pinned
    numerics (session 23: seed 1 falls at 8.23 s). Not the issue's 40 s either way."""
    _, world, falls = _run(WALK_S)
    human = world.human
    assert isinstance(human, BipedHuman)
    assert falls == [] and world.t >= WALK_S - 0.01
    # the hip started at x = -0.13 m
    assert float(human.body.q[0]) + 0.13 >= 0.5 * GAIT_SPEED_M_S * WALK_S
    assert human.strides >= WALK_S / (2.0 * GAIT_STRIDE_S)


def _torques(human: BipedHuman, key: str, s: float, loaded: dict[str, bool], torso: float = 0.0,
             transferring: bool = False) -> np.ndarray:
    """The controller's torques at the gait's pose of domain ``key`` at phase ``s`` (at rest),
    the torso pitched ``torso`` beyond the gait's."""
    q, qd, _ = human.domains[key].at(s)
    body = human.body
    body.q[:], body.v[:] = q[:NH], qd[:NH]
    body.update()
    ankles = {"human": body.ankle_x(), "prosthesis": human._gait_prosthesis_ankle(q, qd)}
    body.q[:], body.v[:] = q[:NH], 0.0
    body.q[2] += torso
    body.update()
    return human.controller.torques(key, s, loaded, ankles, 5e-4, float(q[7]), transferring).copy()


def test_torso_law_acts_only_through_a_loaded_support_leg() -> None:
    """``torso_needs_load``: with the support leg loaded the stance hip holds the torso as
    before (stance hip = torso PD - swing hip, Yin et al.); with neither foot loaded it is its
    own PD (here 0: the joint at its target and at rest), not the torso's moment minus the
    saturated swing hip that scissored the legs (biped.md, "Causes of the falls")."""
    world = _world()
    on = _human(world, controller={"torso_needs_load": True})
    off = _human(world)
    kt, _ = off.controller.gains["torso"]
    loaded = {"human": False, "prosthesis": True}
    np.testing.assert_allclose(_torques(on, "ps", 0.5, loaded, 0.1), _torques(off, "ps", 0.5, loaded, 0.1),
                               atol=1e-9)
    none = {"human": False, "prosthesis": False}
    u_on, u_off = _torques(on, "ps", 0.5, none, 0.1), _torques(off, "ps", 0.5, none, 0.1)
    np.testing.assert_allclose(u_on[:3], u_off[:3], atol=1e-9)
    assert u_off[3] == pytest.approx(float(kt[0]) * -0.1 - u_off[0], abs=1e-6)
    assert u_on[3] == pytest.approx(0.0, abs=1e-4)   # vs ~100 N m of torso moment without it
    # the stance hip's implicit damping: 0 under the torso law, its PD's without it
    assert off.controller.implicit_damping[3] == 0.0 and on.controller.implicit_damping[3] > 0.0


def test_weight_transfer_holds_the_trailing_leg_until_the_prosthesis_has_the_weight() -> None:
    """``weight_transfer_fraction``: early prosthesis stance, intact foot loaded, the weight not
    yet on the prosthesis: the intact knee and ankle are PDs on the stance gains toward the
    angles held at the switch (at rest); the transfer ends once the prosthesis carries the
    share of the body's weight."""
    world = _world()
    # the share rule alone (the acceptance time, biped4's default 0.1 strides, has its own test)
    human = _human(world, controller={"weight_transfer_fraction": 0.5, "weight_acceptance_fraction": 0.0,
                                      "preswing_gains": False, "push_off": False})
    ctrl = human.controller
    q = human.domains["ps"].at(0.2)[0]
    ctrl.transfer_q[:] = q[3:6] + np.array([0.0, 0.1, -0.05])
    u = _torques(human, "ps", 0.2, {"human": True, "prosthesis": True}, transferring=True)
    kp, _ = ctrl.gains["hs"]
    assert u[1] == pytest.approx(float(kp[1]) * 0.1, rel=1e-9)
    assert u[2] == pytest.approx(float(kp[2]) * -0.05, rel=1e-9)
    u_swing = _torques(human, "ps", 0.2, {"human": True, "prosthesis": True}, transferring=False)
    assert abs(u_swing[1] - u[1]) > 10.0     # without the transfer the knee goes to its swing
    # the flag: cleared when the prosthesis takes half the weight
    body = human.body
    body.q[:], body.v[:] = q[:NH], 0.0
    body.update()
    body.fz = 400.0
    human.domain, human._s, human._transferring = "ps", 0.2, True
    human._prosthesis_fz = 0.4 * human._weight_n
    human._control(0.0, 5e-4)
    assert human._transferring
    human._prosthesis_fz = 0.5 * human._weight_n
    human._control(0.0, 5e-4)
    assert not human._transferring


def test_variant_criterion_credits_walking_not_standing() -> None:
    """The re-comparison's criterion (biped.md, "Third step"): a run is credited to its fall
    or end, but no later than one gait stride after its last stride; ranked by the sum over
    seeds, ties within 0.3 s by strides."""
    from hal.sim.biped_variants import GAIT_STRIDE_S, rank, walking_s

    assert walking_s({"reached_s": 10.0, "last_stride_s": 4.506}) == pytest.approx(4.506 + GAIT_STRIDE_S)
    assert walking_s({"reached_s": 3.289, "last_stride_s": 3.0}) == pytest.approx(3.289)
    assert walking_s({"reached_s": 10.0, "last_stride_s": None}) == pytest.approx(GAIT_STRIDE_S)

    def run(v: str, w: float, strides: int) -> dict[str, Any]:
        return {"variant": v, "walking_s": w, "human_strides": strides, "distance_m": 1.0, "fall": "x",
                "reached_s": w}

    order = [r["variant"] for r in rank([run("a", 5.0, 1), run("b", 4.8, 9), run("c", 3.0, 20)])]
    assert order == ["b", "a", "c"]


def test_stance_speed_feedback_is_a_virtual_force_on_the_hip_over_the_planted_foot() -> None:
    """``stance_speed_feedback``: the torques are T_x^T F, F = m w dv, with T_x the hip's
    forward motion per joint motion while the sole stays where it is (checked by finite
    differences of the body's kinematics: each joint moved, the body then moved rigidly to put
    the sole back); only in human single support."""
    world = _world()
    human = _human(world, controller={"stance_speed_feedback": True})
    ctrl, body = human.controller, human.body
    q = human.domains["hs"].at(0.5)[0]
    body.q[:], body.v[:] = q[:NH], 0.0
    body.update()
    dv = 0.1
    tau = ctrl.speed_torques(dv)
    force = ctrl.total_mass * 2.0 * math.pi * 2.0 * dv
    sole = pin.SE3(body.data.oMf[body.sole_frame])
    base = np.array([q[0], 0.0, q[1]])
    eps = 1e-6
    for j in range(3):
        body.q[:] = q[:NH]
        body.q[3 + j] += eps
        body.update()
        back = sole * body.data.oMf[body.sole_frame].inverse()   # rigid motion: sole back in place
        dx = (back.act(base)[0] - base[0]) / eps
        assert tau[j] == pytest.approx(dx * force, abs=1e-3 * abs(force)), j
    # the hip joint does not move the hip over a planted foot (it turns the torso)
    assert abs(tau[0]) < 1e-6 * abs(force)
    body.q[:] = q[:NH]
    body.update()
    off = _human(world)
    for loaded, same in (({"human": True, "prosthesis": False}, False), ({"human": True, "prosthesis": True}, True)):
        u_on, u_off = _torques(human, "hs", 0.5, loaded), _torques(off, "hs", 0.5, loaded)
        assert np.allclose(u_on, u_off, atol=1e-9) is same, loaded


def test_push_off_is_the_gaits_ankle_torque_late_in_stance_and_in_the_transfer() -> None:
    """``push_off``: the stance ankle gets the gait's torque on top of its PD over the second
    half of human stance (none before), and during the weight transfer the gait's torque at the
    end of human stance; the other joints are unchanged."""
    world = _world()
    on = _human(world, controller={"push_off": True})
    off = _human(world, controller={"push_off": False})
    both = {"human": True, "prosthesis": False}
    rows = on.controller.rows
    for s, extra in ((0.3, 0.0), (0.7, float(on.domains["hs"].at(0.7)[2][rows][2]))):
        u_on, u_off = _torques(on, "hs", s, both), _torques(off, "hs", s, both)
        np.testing.assert_allclose(np.delete(u_on - u_off, 2), 0.0, atol=1e-9)
        assert u_on[2] - u_off[2] == pytest.approx(extra, abs=1e-9), s
    assert on.controller.push_off_nm < -50.0     # plantarflexion, the gait's -96 N m
    for h in (on, off):
        h.controller.transfer_q[:] = h.domains["ps"].at(0.1)[0][3:6]
    loaded = {"human": True, "prosthesis": True}
    u_on = _torques(on, "ps", 0.1, loaded, transferring=True)
    u_off = _torques(off, "ps", 0.1, loaded, transferring=True)
    assert u_on[2] - u_off[2] == pytest.approx(on.controller.push_off_nm, abs=1e-9)


def test_phase_needs_contact_holds_the_phase_while_the_stance_foot_is_in_the_air() -> None:
    """``phase_needs_contact``: human stance with the intact foot unloaded (airborne), the phase
    stays where it was; with the foot loaded it follows the hip over the ankle (~0.5 at the
    gait's mid pose); without the switch it follows even in the air."""
    world = _world()
    for switch, load, advances in ((True, 0.0, False), (True, 500.0, True), (False, 0.0, True)):
        human = _human(world, controller={"phase_needs_contact": switch})
        q, qd, _ = human.domains["hs"].at(0.5)
        human.body.q[:], human.body.v[:] = q[:NH], qd[:NH]
        human.body.update()
        human.body.fz = load
        human.domain, human._s = "hs", 0.4
        human._update_phase()
        if advances:
            assert human._s == pytest.approx(0.5, abs=0.02), (switch, load)
        else:
            assert human._s == 0.4


def test_weight_acceptance_outlasts_the_impact_and_restarts_on_a_break() -> None:
    """``weight_acceptance_fraction`` (biped.md, "The weight transfer ended by the landing's
    impact"): the transfer ends only once the prosthesis has held half the weight without a
    break for 0.1 gait strides (0.143 s); a dip below the share starts the count again; the
    intact foot unloading still ends it; with 0 it ends on the first tick (as before)."""
    world = _world()
    human = _human(world, controller={"weight_acceptance_fraction": 0.1})
    need = 0.1 * human._stride_s
    assert need == pytest.approx(0.1 * 1.4286, abs=1e-3)
    q = human.domains["ps"].at(0.2)[0]
    body = human.body

    def tick(t: float, share: float, foot_n: float = 400.0) -> bool:
        body.q[:], body.v[:] = q[:NH], 0.0
        body.update()
        body.fz = foot_n
        human._prosthesis_fz = share * human._weight_n
        human._control(t, 5e-4)
        return human._transferring

    human.domain, human._s, human._transferring = "ps", 0.2, True
    assert tick(0.0, 1.5)                 # the impact's first tick: not yet accepted
    assert tick(0.1, 0.6)
    assert tick(0.12, 0.4)                # a break: the count starts again
    assert tick(0.13, 0.6)
    assert tick(0.13 + need - 0.01, 0.6)
    assert not tick(0.13 + need + 1e-6, 0.6)
    human._transferring, human._accepting_since = True, None
    assert tick(1.0, 0.6)
    assert not tick(1.001, 0.6, foot_n=0.0)   # the trailing foot is off
    human = _human(world, controller={"weight_acceptance_fraction": 0.0})
    human.domain, human._s, human._transferring = "ps", 0.2, True
    assert not tick(0.0, 0.5)             # fraction 0: at once


def test_transfer_push_is_the_speed_force_only_while_the_transfer_holds() -> None:
    """``transfer_speed_feedback`` (biped.md, "Push-off by the trailing leg in the weight
    transfer"): during the transfer the trailing leg's torques are the hold's plus T_x^T F of
    F = m w (v_gait - v) (v over the prosthesis ankle); at rest that is a forward push (the
    gait's speed ~0.9 m/s early in prosthesis stance); out of the transfer nothing changes."""
    world = _world()
    on = _human(world, controller={"transfer_speed_feedback": True})
    off = _human(world)
    for h in (on, off):
        h.controller.transfer_q[:] = h.domains["ps"].at(0.15)[0][3:6]
    loaded = {"human": True, "prosthesis": True}
    u_on = _torques(on, "ps", 0.15, loaded, transferring=True)
    u_off = _torques(off, "ps", 0.15, loaded, transferring=True)
    v_ref = on.controller.hip_over_ankle("ps", 0.15)[1]
    assert v_ref > 0.8
    # at rest (the helper zeroes the body's velocity; the prosthesis ankle's rate is the gait's)
    q, qd, _ = on.domains["ps"].at(0.15)
    vel = 0.0 - on._gait_prosthesis_ankle(q, qd)[1]
    body = on.body
    body.q[:], body.v[:] = q[:NH], 0.0
    body.update()
    push = on.controller.speed_torques(v_ref - vel)
    np.testing.assert_allclose(u_on[:3] - u_off[:3], push, rtol=1e-9, atol=1e-9)
    assert np.abs(push).max() > 50.0
    assert u_on[3] == pytest.approx(u_off[3] - (u_on[0] - u_off[0]), abs=1e-6)   # torso law: - swing hip
    np.testing.assert_allclose(_torques(on, "ps", 0.15, loaded), _torques(off, "ps", 0.15, loaded), atol=1e-9)


def test_preswing_gains_release_the_loaded_trailing_leg_after_the_transfer() -> None:
    """``preswing_gains`` (biped.md, "Pre-swing gains for the trailing leg"): in prosthesis
    stance, once the transfer is over, a loaded intact leg gets the torques of an unloaded
    (swing) one, not the stance gains' drive toward the swing targets that launched the body;
    while the transfer holds it, the stance gains as before; human stance is unchanged."""
    world = _world()
    on = _human(world, controller={"preswing_gains": True})
    off = _human(world, controller={"preswing_gains": False})
    both = {"human": True, "prosthesis": True}
    swinging = {"human": False, "prosthesis": True}
    u_on = _torques(on, "ps", 0.2, both)
    np.testing.assert_allclose(u_on, _torques(off, "ps", 0.2, swinging), atol=1e-9)
    u_old = _torques(off, "ps", 0.2, both)
    assert abs(u_old[1]) > 3.0 * abs(u_on[1]) > 0.0     # the stance knee gain (1240 vs 267 N m/rad)
    kp_h, _ = off.controller.gains["hs"]
    kp_s, _ = off.controller.gains["ps"]
    assert kp_h[1] > 4.0 * kp_s[1] and kp_h[2] > 40.0 * kp_s[2]
    for h in (on, off):
        h.controller.transfer_q[:] = h.domains["ps"].at(0.1)[0][3:6]
    np.testing.assert_allclose(_torques(on, "ps", 0.2, both, transferring=True),
                               _torques(off, "ps", 0.2, both, transferring=True), atol=1e-9)
    np.testing.assert_allclose(_torques(on, "hs", 0.5, both), _torques(off, "hs", 0.5, both), atol=1e-9)


def test_swing_time_floor_keeps_the_phase_at_the_gaits_pace_or_ahead() -> None:
    """``swing_time_floor`` (biped.md, "The swing at its own pace"): the phase is the later of
    the state phase and the time in the domain over the gait's duration, in prosthesis stance
    only with ``prosthesis_stance``, in both domains with ``both``; never behind the state."""
    world = _world()
    for floor, ps_s, hs_s in (("none", 0.2, 0.2), ("prosthesis_stance", 0.7, 0.2), ("both", 0.7, 0.7)):
        human = _human(world, controller={"swing_time_floor": floor})
        for key, expected in (("ps", ps_s), ("hs", hs_s)):
            human.domain, human.t_domain, human._s = key, 1.0, 0.2
            human._phase_floor(1.0 + 0.7 * human.domains[key].duration_s)
            assert human._s == pytest.approx(expected), (floor, key)
            human._s = 0.9                      # the state ahead of the clock: kept
            human._phase_floor(1.0 + 0.7 * human.domains[key].duration_s)
            assert human._s == pytest.approx(0.9)


def test_prosthesis_step_bound_is_the_pendulums_orbital_energy() -> None:
    """``prosthesis_step_bound`` (biped.md, "The prosthesis step bounded by the speed it lands
    with"): d_max = sqrt(v^2 - v_min^2) / omega, 0 at or below the gait's lowest
    prosthesis-stance speed, above the gait's own landing (0.256 m) at its landing speed
    (0.99 m/s); a slow body's swinging prosthesis is held back, nothing else changes."""
    world = _world()
    # the gait the biped config walks (on the third-pass gait the bound, 0.226 m at its landing
    # speed, is short of its step, 0.279 m: biped.md)
    gait = "optimized_subject1_second_pass"
    on = _human(world, gait_report=gait, controller={"prosthesis_step_bound": True})
    off = _human(world, gait_report=gait)
    ctrl = on.controller
    assert ctrl.v_min_ps == pytest.approx(0.363, abs=1e-3)
    assert ctrl.step_bound(ctrl.v_min_ps) == 0.0 and ctrl.step_bound(0.1) == 0.0
    assert ctrl.step_bound(0.7) == pytest.approx(math.sqrt(0.49 - ctrl.v_min_ps ** 2) / ctrl.omega)
    gait_landing = -ctrl.hip_over_ankle("ps", 0.0)[0]
    assert ctrl.step_bound(float(on.domains["ps"].qd[0, 0])) > gait_landing > 0.25
    swinging = {"human": True, "prosthesis": False}
    u_on, u_off = _torques(on, "hs", 0.9, swinging), _torques(off, "hs", 0.9, swinging)
    # at rest (the helper's body) d_max = 0: the thigh target goes back to vertical, the
    # residual hip extends (its angle is torso - thigh pitch) and the torso law takes it up
    assert u_on[3] < u_off[3] - 10.0
    assert u_on[0] - u_off[0] == pytest.approx(-(u_on[3] - u_off[3]), abs=1e-6)
    np.testing.assert_allclose(u_on[1:3], u_off[1:3], atol=1e-9)
    for key, loaded in (("hs", {"human": True, "prosthesis": True}), ("ps", {"human": False, "prosthesis": True})):
        np.testing.assert_allclose(_torques(on, key, 0.9, loaded), _torques(off, key, 0.9, loaded), atol=1e-9)


def test_prosthesis_landing_placement_puts_the_worn_ankle_at_the_extrapolated_com_less_the_gaits_margin() -> None:
    """``prosthesis_landing_placement`` (biped.md, "Seventh step"): the reach v / omega - b is
    the gait's own landing (0.256 m) at the gait's landing speed and shorter for a slower body;
    the thigh pitch it gives puts the prosthesis ankle, through the device geometry at the knee
    the person sees, exactly that far ahead; in the landing window a slow body's swinging
    prosthesis is held back (the torso law takes the reaction), before it and with the
    prosthesis loaded nothing changes."""
    world = _world()
    gait = "optimized_subject1_second_pass"
    on = _human(world, gait_report=gait, controller={"prosthesis_landing_placement": True})
    off = _human(world, gait_report=gait)
    ctrl = on.controller
    d0, v0 = ctrl.hip_over_ankle("ps", 0.0)
    assert ctrl.landing_margin == pytest.approx(0.0397, abs=1e-3)
    assert ctrl.landing_reach(v0) == pytest.approx(-d0, abs=1e-9) and -d0 > 0.25
    assert ctrl.landing_reach(0.6) == pytest.approx(0.6 / ctrl.omega - ctrl.landing_margin)
    assert ctrl.landing_reach(0.6) < 0.15
    for dx, knee in ((0.256, 0.32), (0.14, 0.45), (0.05, 1.0), (-0.04, 0.0)):
        phi = ctrl.prosthesis_thigh_for(dx, knee)
        # the ankle from the socket the person wears: socket at the thigh's end, pitch phi
        socket_x = -ctrl.residual_length * math.sin(phi)
        ankle_x, _ = on._ankle_from_socket(socket_x, phi, knee, 0.0, 0.0, 0.0)
        assert ankle_x == pytest.approx(dx, abs=1e-9)
    swinging = {"human": True, "prosthesis": False}
    # at rest (the helper's body) the reach is -b: behind the hip, the residual hip extends
    u_on, u_off = _torques(on, "hs", 0.9, swinging), _torques(off, "hs", 0.9, swinging)
    assert u_on[3] < u_off[3] - 10.0
    assert u_on[0] - u_off[0] == pytest.approx(-(u_on[3] - u_off[3]), abs=1e-6)
    np.testing.assert_allclose(u_on[1:3], u_off[1:3], atol=1e-9)
    before = ctrl.config.min_domain_fraction - 0.05
    np.testing.assert_allclose(_torques(on, "hs", before, swinging), _torques(off, "hs", before, swinging), atol=1e-9)
    for key, loaded in (("hs", {"human": True, "prosthesis": True}), ("ps", {"human": False, "prosthesis": True})):
        np.testing.assert_allclose(_torques(on, key, 0.9, loaded), _torques(off, key, 0.9, loaded), atol=1e-9)


def test_load_release_keeps_a_foot_felt_loaded_through_a_short_lift() -> None:
    """``load_release_s`` (biped.md, "Seventh step"): the intact foot that leaves the floor is
    still the stance foot to the controller for the release time (the torques are those of the
    loaded foot), and a swing foot after it; a load is felt at once; 0 is the plant-rate load."""
    world = _world()
    gait = "optimized_subject1_second_pass"
    sensing = _human(world, gait_report=gait, controller={"load_release_s": 0.1})
    plain = _human(world, gait_report=gait)
    for h in (sensing, plain):
        q, qd, _ = h.domains["hs"].at(0.6)
        h.body.q[:], h.body.v[:] = q[:NH], qd[:NH]
        h.body.update()
        h.domain, h._s = "hs", 0.6
        h._prosthesis_fz = 0.0
        h._prosthesis_ankle = h._gait_prosthesis_ankle(q, qd)

    def u(h: BipedHuman, fz: float, t: float) -> np.ndarray:
        h.body.fz = fz
        return h._control(t, 5e-4).copy()

    loaded = u(plain, 600.0, 1.0)
    np.testing.assert_allclose(u(sensing, 600.0, 1.0), loaded, atol=1e-9)
    lifted = u(plain, 0.0, 1.05)
    assert np.max(np.abs(lifted - loaded)) > 1.0          # the plant-rate rule: swing gains at once
    np.testing.assert_allclose(u(sensing, 0.0, 1.05), loaded, atol=1e-9)   # 50 ms off: still stance
    np.testing.assert_allclose(u(sensing, 0.0, 1.099), loaded, atol=1e-9)
    np.testing.assert_allclose(u(sensing, 0.0, 1.101), lifted, atol=1e-9)  # past 0.1 s: a swing leg
    np.testing.assert_allclose(u(sensing, 600.0, 1.102), loaded, atol=1e-9)  # a load at once
    assert sensing._sensed_load({"human": False, "prosthesis": False}, 1.15) == {"human": True, "prosthesis": False}
    # "stance": only the domain's stance foot is held; the other foot's lift is felt at once
    stance_only = _human(world, gait_report=gait, controller={"load_release_s": 0.1, "load_release_feet": "stance"})
    for domain, held in (("hs", "human"), ("ps", "prosthesis")):
        stance_only.domain = domain
        stance_only._sensed_load({"human": True, "prosthesis": True}, 2.0)
        felt = stance_only._sensed_load({"human": False, "prosthesis": False}, 2.05)
        assert felt == {"human": held == "human", "prosthesis": held == "prosthesis"}
        assert stance_only._sensed_load({"human": False, "prosthesis": False}, 2.11) == {"human": False, "prosthesis": False}


# ---------------------------------------------------------------- the four-domain report (biped5)
MULTICONTACT = ["gait=optimized_subject1_multicontact", "sim.human.params.gait_report=optimized_subject1_multicontact"]


def test_four_domain_report_loads_its_domains_contacts_and_double_supports() -> None:
    world = _world(MULTICONTACT)
    human = world.human
    assert isinstance(human, BipedHuman) and human.four_domain
    doms = human.domains
    assert list(doms) == ["ph", "ps", "pt", "hs"]
    assert doms["ph"].contacts == (("prosthesis", "heel"), ("human", "toe"))
    assert doms["pt"].contacts == (("prosthesis", "toe"), ("human", "heel"))
    assert [doms[k].double_support for k in doms] == [True, False, True, False]
    assert [doms[k].stance_foot for k in doms] == ["prosthesis", "prosthesis", "human", "human"]
    # 60:40: each double support 1/6 of the prosthesis stance (ph + ps + pt)
    ph, ps, pt = (doms[k].duration_s for k in ("ph", "ps", "pt"))
    assert ph / (ph + ps + pt) == pytest.approx(1.0 / 6.0, abs=1e-6)
    assert (ph + ps + pt) / sum(d.duration_s for d in doms.values()) == pytest.approx(0.6, abs=1e-6)
    # the phase variable (hip over the domain's stance ankle) rises through every domain
    for key, (_, d, _) in human.controller._hip_table.items():
        assert np.all(np.diff(d) > 0.0), key
    # a two-domain report is unchanged: no contacts listed, no double support
    two = _world().human
    assert isinstance(two, BipedHuman) and not two.four_domain
    assert all(d.contacts == () and not d.double_support for d in two.domains.values())


@pytest.mark.parametrize(("edit", "words"), [
    (lambda d: d["domains"]["pt"].update(contacts=[["prosthesis", "toe"]]),
     "domain pt: contacts are [['prosthesis', 'toe']], expected [['prosthesis', 'toe'], ['human', 'heel']]"),
    (lambda d: d["domains"]["ph"].pop("contacts"), "domain ph: missing or malformed field"),
    (lambda d: d["domains"].pop("pt"), "found ['hs', 'ph', 'ps']"),
    (lambda d: d["domains"]["hs"]["q"].pop(), "domain hs: q has shape (8,"),
])
def test_a_malformed_four_domain_report_names_what_is_wrong(tmp_path: Path, edit: Any, words: str) -> None:
    report = json.loads((REPO / "configs/gaits/optimized_subject1_multicontact.report.json").read_text())
    edit(report["trajectory"])
    path = tmp_path / "edited.report.json"
    path.write_text(json.dumps(report))
    world = _world()
    with pytest.raises(HumanConfigError, match=re.escape(words)):
        _human(world, gait_report=str(path))


def test_four_domain_switches_follow_the_contact_guards() -> None:
    """ph -> ps at the human toe-off, ps -> pt at the human strike (not before
    min_domain_fraction), pt -> hs at the prosthesis toe-off, hs -> ph at the prosthesis
    strike (one stride); the prosthesis stance fraction runs through ph, ps, pt."""
    human = _world(MULTICONTACT).human
    assert isinstance(human, BipedHuman)
    human._d_offset = 0.0
    human.domain, human._s, human._human_loaded, human._prosthesis_fz = "ps", 0.5, False, 800.0
    human.body.fz = 200.0              # a human strike too early in the swing: no switch
    human._domain_switch(1.0)
    assert human.domain == "ps" and human.human_strikes == 1
    human.body.fz = 0.0
    human._domain_switch(1.01)
    human._s = 0.8
    human.body.fz = 200.0              # the strike late in the swing: pre-swing double support
    human._domain_switch(1.02)
    assert human.domain == "pt" and human.t_domain == 1.02 and human._s == 0.0
    human._domain_switch(1.03)         # both feet loaded: stays
    assert human.domain == "pt"
    assert human.in_stance(1.03) == pytest.approx(5.0 / 6.0, abs=1e-6)
    human._prosthesis_fz = 0.0         # prosthesis toe-off
    human._domain_switch(1.10)
    assert human.domain == "hs" and human.in_stance(1.10) == -1.0
    human._s = 0.5
    human._prosthesis_fz = 300.0       # a prosthesis strike early in its swing: no switch
    human._domain_switch(1.2)
    assert human.domain == "hs" and human.strides == 0
    human._s = 0.75
    human._domain_switch(1.5)          # the prosthesis heel strike: loading response
    assert human.domain == "ph" and human.strides == 1 and human.stride_t == [1.5]
    assert not human._transferring     # the double support is the gait's transfer, not the hold
    human._s = 0.5
    assert human.in_stance(1.5) == pytest.approx(0.5 / 6.0, abs=1e-6)
    human.body.fz = 0.0                # the human toe-off ends it at once
    human._domain_switch(1.55)
    assert human.domain == "ps" and human.in_stance(1.55) == pytest.approx(1.0 / 6.0, abs=1e-6)


def test_two_domain_runs_are_bit_identical_to_before_the_four_domain_change() -> None:
    """The digest of the 2 s state (plant, body, coupling) on the shipped two-domain config,
    taken on main before biped5's change (seed 1 and 2): the four-domain path changes nothing
    for a two-domain report. Re-taken in session 23 on the pinned numerics
    (framework/_numerics.py) from the same commit before biped5 (d5d5b3b^), which gives these
    digests as main does; the first pins were an AVX-512 machine's bits."""
    import hashlib
    pinned = {1: "a579778d395079ee957c6e0c9ca3fe8a8fbd882be34cb268687a1136f7b3c84d",
              2: "e4a2ee8c14c57bb3ddd20cb0ea0599215f81df3fdf013e3452cd0386c9658d46"}
    for seed, digest in pinned.items():
        _, world, falls = _run(2.0, [f"sim.seed={seed}"])
        human = world.human
        assert isinstance(human, BipedHuman) and not falls
        got = hashlib.sha256(b"".join(a.tobytes() for a in (world.plant.state, human.body.q, human.body.v,
                                                               human.coupling))).hexdigest()
        assert got == digest, seed


def test_four_domain_double_support_plays_the_gait_not_the_two_domain_patches() -> None:
    """In ph the loaded trailing intact ankle applies the gait's torque (its roll off the toe,
    the push-off's place) and the swing clearance bump is off; in ps (single support) the bump
    acts on the swinging knee."""
    world = _world(MULTICONTACT)
    gait = "optimized_subject1_multicontact"
    humans = {name: _human(world, gait_report=gait, controller=params) for name, params in (
        ("base", {}), ("no_push", {"push_off": False}), ("no_bump", {"swing_clearance_m": 0.0}))}

    def torques(h: BipedHuman, key: str, loaded: dict[str, bool]) -> np.ndarray:
        q, qd, _ = h.domains[key].at(0.5)
        h.body.q[:], h.body.v[:] = q[:NH], qd[:NH]
        h.body.update()
        ankles = {"human": h.body.ankle_x(), "prosthesis": h._gait_prosthesis_ankle(q, qd)}
        return np.asarray(h.controller.torques(key, 0.5, loaded, ankles, 5e-4, float(q[7])))

    both = {"human": True, "prosthesis": True}
    tau = humans["base"].domains["ph"].at(0.5)[2][humans["base"].controller.rows]
    diff = torques(humans["base"], "ph", both) - torques(humans["no_push"], "ph", both)
    assert abs(float(tau[2])) > 0.1                      # there is a gait ankle torque to apply
    np.testing.assert_allclose(diff, [0.0, 0.0, float(tau[2]), 0.0], atol=1e-9)
    np.testing.assert_allclose(torques(humans["base"], "ph", both), torques(humans["no_bump"], "ph", both),
                               atol=1e-9)
    swing = {"human": False, "prosthesis": True}
    bump = torques(humans["base"], "ps", swing) - torques(humans["no_bump"], "ps", swing)
    assert abs(float(bump[1])) > 1.0                     # the swing knee lifted by the bump


def test_double_support_stance_gains_keep_the_loaded_trailing_leg_a_stance_leg() -> None:
    """``double_support_stance_gains``: in ph the loaded intact knee answers a deflection with
    the human-stance gain; without it (and in the single support ps either way) with the
    pre-swing release's swing-side gain."""
    world = _world(MULTICONTACT)
    gait = "optimized_subject1_multicontact"
    on = _human(world, gait_report=gait, controller={"double_support_stance_gains": True})
    off = _human(world, gait_report=gait)
    both = {"human": True, "prosthesis": True}

    def knee_gain(h: BipedHuman, key: str) -> float:
        q, qd, _ = h.domains[key].at(0.5)
        out = []
        for dq in (0.0, 0.01):
            h.body.q[:], h.body.v[:] = q[:NH], qd[:NH]
            h.body.q[4] += dq
            h.body.update()
            ankles = {"human": h.body.ankle_x(), "prosthesis": h._gait_prosthesis_ankle(q, qd)}
            h.body.q[4] = q[4] + dq
            h.body.update()
            out.append(float(h.controller.torques(key, 0.5, both, ankles, 5e-4, float(q[7]))[1]))
        return (out[0] - out[1]) / 0.01

    kp_stance, kp_swing = on.controller.gains["hs"][0][1], on.controller.gains["ps"][0][1]
    assert kp_stance > 2.0 * kp_swing
    assert knee_gain(on, "ph") == pytest.approx(kp_stance, rel=1e-6)
    assert knee_gain(off, "ph") == pytest.approx(kp_swing, rel=1e-6)
    assert knee_gain(on, "ps") == pytest.approx(kp_swing, rel=1e-6)


def test_four_domain_walk_cycles_the_domains_in_order_in_the_loop() -> None:
    """The shipped config on the multi-contact files for 1.2 s (seed 1): every switch is to the
    cycle's next domain, all four are entered, and the stride is counted at the prosthesis
    strike (hs -> ph; biped.md "Measured: the multi-contact gait": 0.826 s)."""
    from hal.sim.biped_human import FOUR_NEXT

    config = load_config(CONFIG, ["duration_s=1.2", *MULTICONTACT])
    loop = ControlLoop.from_config(config, telemetry=False)
    human = loop.services.get("sim").world.human  # type: ignore[union-attr]
    assert isinstance(human, BipedHuman)
    switches: list[tuple[str, str, float]] = []
    enter = human._enter

    def logged(key: str, t: float) -> None:
        switches.append((human.domain, key, t))
        enter(key, t)

    human._enter = logged  # type: ignore[method-assign]
    loop.services.start()
    loop.hal.start()
    try:
        for i in range(round(1.2 / loop.dt)):
            if not loop.tick(i, i * loop.dt, 0.0):
                break
    finally:
        loop.hal.stop()
        loop.services.stop()
    assert all(FOUR_NEXT[a] == b for a, b, _ in switches), switches
    assert [b for _, b, _ in switches[:4]] == ["pt", "hs", "ph", "ps"], switches
    strike = next(t for a, b, t in switches if (a, b) == ("hs", "ph"))
    assert human.strides >= 1 and human.stride_t[0] == strike
    assert 0.7 < strike < 0.95


def test_prosthesis_speed_feedback_is_the_speed_force_through_the_strut_within_the_cap() -> None:
    """``prosthesis_speed_feedback`` (biped.md, "Sixth step"): in prosthesis single support the
    residual hip adds -F h, F = m w (v_gait - v), h the gait's hip height, at most 1 N m/kg
    either way with the knee-keyed extension; nothing while the intact foot is loaded, nothing
    on the other joints, and off by default."""
    assert BipedConfig().controller.prosthesis_speed_feedback is False
    world = _world()
    on = _human(world, controller={"prosthesis_speed_feedback": True, "hip_extension_nm_per_rad": 0.0})
    off = _human(world, controller={"hip_extension_nm_per_rad": 0.0})
    ctrl = on.controller
    mass = world.human.ctx.subject.mass_kg
    s = 0.5
    q, qd, _ = on.domains["ps"].at(s)
    d_ref, v_ref = ctrl.hip_over_ankle("ps", s)
    for dv in (0.0, 0.02, -0.02, 0.5):
        # the body moving slower than the gait by dv over the prosthesis ankle
        ankles = {"human": (0.0, 0.0), "prosthesis": (float(q[0]) - d_ref, float(qd[0]) - v_ref + dv)}
        for loaded, active in (({"human": False, "prosthesis": True}, True),
                               ({"human": True, "prosthesis": True}, False)):
            u = {}
            for name, human in (("on", on), ("off", off)):
                body = human.body
                body.q[:], body.v[:] = q[:NH], qd[:NH]
                body.update()
                u[name] = human.controller.torques("ps", s, loaded, ankles, 5e-4, float(q[7])).copy()
            np.testing.assert_allclose(u["on"][:3], u["off"][:3], atol=1e-9)
            force = ctrl.total_mass * 2.0 * math.pi * 2.0 * dv
            expected = -min(max(force * float(q[1]), -mass), mass) if active else 0.0
            assert u["on"][3] - u["off"][3] == pytest.approx(expected, abs=1e-6), (dv, loaded)
    assert ctrl.total_mass * 2.0 * math.pi * 2.0 * 0.5 * float(q[1]) > mass   # 0.5 m/s: at the cap


def test_prosthesis_speed_reaction_on_the_swing_hip_leaves_the_torso_law_as_it_is() -> None:
    """``prosthesis_speed_reaction: swing_hip`` (biped.md, "Fourth candidate"): the residual hip
    gets the speed law's moment as before and the intact swing hip its opposite, so the moment
    the two hips put on the torso is the speed law off's; the knee-keyed share is not mirrored."""
    world = _world()
    on = _human(world, controller={"prosthesis_speed_feedback": True, "prosthesis_speed_reaction": "swing_hip"})
    torso = _human(world, controller={"prosthesis_speed_feedback": True})
    off = _human(world)
    s = 0.5
    q, qd, _ = on.domains["ps"].at(s)
    d_ref, v_ref = on.controller.hip_over_ankle("ps", s)
    single = {"human": False, "prosthesis": True}
    for dv, knee in ((0.1, float(q[7])), (-0.1, float(q[7])), (0.1, float(q[7]) + 0.2)):
        ankles = {"human": (0.0, 0.0), "prosthesis": (float(q[0]) - d_ref, float(qd[0]) - v_ref + dv)}
        u = {}
        for name, human in (("on", on), ("torso", torso), ("off", off)):
            body = human.body
            body.q[:], body.v[:] = q[:NH], qd[:NH]
            body.update()
            u[name] = human.controller.torques("ps", s, single, ankles, 5e-4, knee).copy()
        assert u["on"][3] == pytest.approx(u["torso"][3], abs=1e-9)       # the same residual hip
        assert abs(u["on"][3] - u["off"][3]) > 1.0
        # the speed share (the whole difference when the knee is within its tolerance) mirrored
        mirrored = -(u["on"][3] - u["off"][3])
        if knee == float(q[7]):
            assert u["on"][0] + u["on"][3] == pytest.approx(u["off"][0] + u["off"][3], abs=1e-6)
            assert u["on"][0] - u["torso"][0] == pytest.approx(mirrored, abs=1e-6)
        else:   # a flexed knee: only the speed share is mirrored, the knee-keyed share is not
            assert u["on"][0] - u["torso"][0] == pytest.approx(
                -(u["torso"][3] - u["off"][3]), abs=1e-6)
        np.testing.assert_allclose(u["on"][1:3], u["off"][1:3], atol=1e-9)


def test_torso_target_mean_holds_the_gaits_stride_mean_pitch_through_the_stance_hip() -> None:
    """``torso_target: mean`` (biped.md, "Fifth candidate"): the torso law's target is the gait's
    torso pitch averaged over the stride in time, held still; only the stance hip (the torso
    law's joint) changes, by the torso PD on the difference; the swing thigh keeps the gait's."""
    world = _world()
    gait = "optimized_subject1_second_pass"
    mean = _human(world, gait_report=gait, controller={"torso_target": "mean"})
    plain = _human(world, gait_report=gait)
    doms = mean.domains
    expected = sum(float(np.mean((d.q[2, 1:] + d.q[2, :-1]) / 2.0)) * d.duration_s for d in doms.values()) \
        / sum(d.duration_s for d in doms.values())
    assert mean.controller.torso_mean == pytest.approx(expected, abs=1e-3)   # uniform samples
    assert 0.05 < mean.controller.torso_mean < 0.1
    kt = mean.controller.gains["torso"][0][0]
    for key, s, loaded, stance in (("hs", 0.3, {"human": True, "prosthesis": False}, 0),
                                   ("ps", 0.5, {"human": False, "prosthesis": True}, 3)):
        u_mean, u_gait = _torques(mean, key, s, loaded), _torques(plain, key, s, loaded)
        gait_torso = float(doms[key].at(s)[0][2])
        assert u_mean[stance] - u_gait[stance] == pytest.approx(kt * (mean.controller.torso_mean - gait_torso), abs=1e-6)
        others = [k for k in range(4) if k != stance]
        np.testing.assert_allclose(u_mean[others], u_gait[others], atol=1e-9)


def test_the_protocols_epsilon_tracks_the_stance_knee_and_the_body_falls_in_its_second_stance() -> None:
    """biped.md "Sixth step", seed 1: at epsilon 0.025 the knee follows the gait in the first
    prosthesis stance (mean error under 0.03 rad against over 0.08 at 0.1); in the second the
    prosthesis unloads (under 50 N) before the hip goes down; the fall comes in that stance,
    while at 0.1 the body walks through it."""
    from hal.sim.biped_trace import COLUMNS, stances, trace

    c = {name: k for k, name in enumerate(COLUMNS)}
    stiff, fall = trace(2.0, ["controllers.knee.params.epsilon=0.025", "sim.seed=1"])
    soft, fall_soft = trace(2.0, ["controllers.knee.params.epsilon=0.1", "sim.seed=1"])
    # the fall's kind: the hip down (the AVX-512 machine's bits) or, on the pinned numerics,
    # the torso past its limit first (1.77 s), both in the second stance (checked below)
    assert ("biped human hip" in fall or "biped human torso" in fall) and fall_soft == ""
    t_fall = float(fall.split()[0].removeprefix("t="))
    a, b = stances(stiff), stances(soft)
    assert a[0]["knee_err_mean_rad"] < 0.03 < 0.08 < b[0]["knee_err_mean_rad"]
    assert len(a) == 2 and 1.0 < a[1]["start_s"] < 1.2
    second = stiff[stiff[:, c["t"]] >= a[1]["start_s"]]
    unloaded = np.flatnonzero(second[:, c["prosthesis_fz"]] < 50.0)
    down = np.flatnonzero(second[:, c["hip_h"]] < 0.80)
    assert unloaded.size and down.size and unloaded[0] < down[0]
    assert a[1]["start_s"] < t_fall
    assert float(soft[-1, c["t"]]) > 1.99


def test_trace_summaries_split_the_prosthesis_stances_and_find_the_first_departure() -> None:
    """``biped_trace.stances`` cuts one summary per run of prosthesis-stance ticks and
    ``first_departures`` names the first tick outside the first 0.5 s range widened by the band."""
    from hal.sim.biped_trace import COLUMNS, first_departures, stances

    c = {name: k for k, name in enumerate(COLUMNS)}
    t = np.arange(200) * 0.01
    data = np.zeros((t.size, len(COLUMNS)))
    data[:, c["t"]] = t
    data[:, c["ps"]] = ((t < 0.5) | ((t >= 1.0) & (t < 1.5))).astype(float)
    data[:, c["knee_des"]] = 0.3
    data[:, c["knee"]] = np.where(t >= 1.0, 0.5, 0.31)
    data[:, c["hip_h"]] = 0.85 + np.where(t < 0.5, 0.01 * np.sin(20 * t), 0.0) - np.where(t > 1.2, t - 1.2, 0.0)
    out = stances(data)
    assert [s["start_s"] for s in out] == [0.0, 1.0] and [s["length_s"] for s in out] == [0.49, 0.49]
    assert out[0]["knee_err_mean_rad"] == pytest.approx(0.01) and out[1]["knee_err_max_rad"] == pytest.approx(0.2)
    # hip 0.84-0.86 in the first 0.5 s, band 0.03: below 0.81 once t - 1.2 > 0.04 (t = 1.25 s)
    dep = first_departures(data, {"hip_h": 0.03, "torso": 0.1})
    assert dep["hip_h"] == pytest.approx(1.25, abs=0.011) and dep["torso"] is None


def test_trace_landings_give_the_strike_geometry_and_the_stance_before_it() -> None:
    """``biped_trace.landings``: one row per prosthesis landing after the first stance, with the
    ankle ahead of the hip recovered from the extrapolated hip (x + v / omega over the ankle),
    the speed lost since mid-stance, the prosthesis load in the swing, and the last one marked."""
    from hal.sim.biped_trace import COLUMNS, landings

    c = {name: k for k, name in enumerate(COLUMNS)}
    t = np.arange(300) * 0.01
    data = np.zeros((t.size, len(COLUMNS)))
    data[:, c["t"]] = t
    ps = (t < 0.5) | ((t >= 1.0) & (t < 1.5)) | (t >= 2.0)
    data[:, c["ps"]] = ps.astype(float)
    data[:, c["s"]] = np.where(ps, 0.0, (t % 1.0 - 0.5) / 0.5)
    data[:, c["hip_h"]] = 0.85
    data[:, c["vx"]] = np.where(ps, 0.6, 1.1)
    data[:, c["knee"]] = np.where(t >= 2.0, 0.45, 1.0)
    omega = math.sqrt(GRAVITY / 0.85)
    data[:, c["xcom_minus_stance_ankle"]] = 0.6 / omega - np.where(t >= 2.0, 0.25, 0.05)
    data[(t > 1.8) & (t < 1.85), c["prosthesis_fz"]] = 500.0   # a mid-swing strike before the last
    data[:, c["human_fz"]] = np.where(ps, 0.0, 600.0)
    data[(t > 1.805) & (t < 1.835), c["human_fz"]] = 0.0        # its stance foot off for 3 ticks
    out = landings(data)
    assert [r["stance_foot_off_ticks"] for r in out] == [0, 3]
    assert out[0]["stance_foot_off_at_s"] is None and out[1]["stance_foot_off_at_s"] == pytest.approx(0.62)
    assert [r["t_s"] for r in out] == [1.0, 2.0] and [r["last"] for r in out] == [False, True]
    assert [r["ankle_ahead_m"] for r in out] == [pytest.approx(0.05, abs=1e-3), pytest.approx(0.25, abs=1e-3)]
    assert out[1]["xcom_over_ankle_m"] == pytest.approx(0.6 / omega - 0.25, abs=1e-3)
    assert [r["speed_drop_m_s"] for r in out] == [pytest.approx(0.5), pytest.approx(0.5)]
    assert [r["prosthesis_fz_in_swing_n"] for r in out] == [0.0, 500.0]
    assert out[1]["knee_rad"] == 0.45 and out[0]["human_stance_s"] == pytest.approx(0.49)
