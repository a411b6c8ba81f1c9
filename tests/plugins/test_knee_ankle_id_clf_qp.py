"""knee_ankle_id_clf_qp: heel-toe contact guard, the QP against the model, the fallback
pair in the manager, config errors (docs/decisions/knee-ankle.md)."""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from framework.config.device import DeviceSpec
from framework.config.errors import ConfigError
from framework.config.loader import load_config, load_data_file
from framework.config.models import SafetyConfig
from framework.config.subject import SubjectSpec
from framework.controller import ControlInputs, ControllerContext
from framework.gait import Gait
from framework.insole import insole_layout
from framework.limits import joint_limits
from framework.manager import ControllerLoadError, ControllerManager
from framework.registry import default_registry
from framework.signals import Domain, EstimatedState, InsoleFrame, QpStatus, SampleMeta, SensorFrame
from plugins.ankle_setpoint_pd import AnkleSetpointPD, AnkleSetpointPDConfig
from plugins.id_clf_qp import IdClfQp, IdClfQpConfig
from plugins.knee_ankle_id_clf_qp import (
    DELTA,
    LAM,
    ContactDomain,
    HeelToeGuard,
    KneeAnkleIdClfQp,
    KneeAnkleIdClfQpConfig,
    U,
)
from plugins.qp_backends import QpResult
from plugins.trajectory_pd import TrajectoryPD
from tests.control.states import stance_state, swing_state

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
DATA = Path(__file__).resolve().parent / "data"
GAIT = str(CONFIGS / "gaits" / "normative.yaml")
H, F, T, N = ContactDomain.HEEL, ContactDomain.FLAT, ContactDomain.TOE, ContactDomain.NON_STANCE


def guard_for(device: DeviceSpec, **params: float) -> HeelToeGuard:
    ctrl = make(device, **params)
    return ctrl.guard


def make(device: DeviceSpec, **params: object) -> KneeAnkleIdClfQp:
    ctrl = KneeAnkleIdClfQp(KneeAnkleIdClfQpConfig.model_validate({"epsilon": 0.025, **params}), "knee")
    subject = load_data_file("subjects", "subject1", SubjectSpec, CONFIGS)
    ctrl.configure(ControllerContext("knee", 166.0, device, subject, GAIT))
    return ctrl


def run_guard(guard: HeelToeGuard, rows: np.ndarray) -> list[tuple[ContactDomain, float]]:
    """(sub-domain, start time) of each run of the guard's output over (t, domain, heel N, forefoot N) rows."""
    runs: list[tuple[ContactDomain, float]] = []
    for t, domain, heel, fore in rows.tolist():
        d = guard.update(int(domain) == int(Domain.STANCE), heel, fore, t)
        if not runs or runs[-1][0] != d:
            runs.append((d, t))
    return runs


def stances_of(runs: list[tuple[ContactDomain, float]]) -> list[list[ContactDomain]]:
    """The sub-domain sequence of each stance (non-stance separates them)."""
    stances: list[list[ContactDomain]] = []
    for d, _ in runs:
        if d == N:
            stances.append([])
        elif stances:
            stances[-1].append(d)
        else:
            stances.append([d])
    return [s for s in stances if s]


def assert_forward_only(stances: list[list[ContactDomain]]) -> None:
    """Every stance: heel -> flat -> toe order, each at most once, nothing re-entered."""
    for s in stances:
        assert len(set(s)) == len(s), s
        assert s == sorted(s), s


def rows_of(t: np.ndarray, stance: np.ndarray, heel: np.ndarray, fore: np.ndarray) -> np.ndarray:
    return np.stack([t, np.where(stance, 0, 1), heel, fore], axis=1)


# ------------------------------------------------------------------ guard

def test_regions_and_thresholds_come_from_the_insole(device: DeviceSpec) -> None:
    ctrl = make(device)
    g = ctrl.guard
    assert (g.on_n, g.off_n, g.min_dwell_s, g.min_flat_s) == (20.0, 10.0, 0.03, 0.1)
    layout = insole_layout(device.foot.insole)
    frac = (layout.x_m - device.foot.insole.heel_x_m) / device.foot.insole.length_m
    heel, fore = ctrl._heel_w > 0, ctrl._fore_w > 0
    assert heel.sum() == np.count_nonzero(frac < 0.30) == 28
    assert fore.sum() == np.count_nonzero(frac > 0.70) == 38
    assert not np.any(heel & fore)
    # 1 kPa on every heel cell is the heel cells' area in kN
    assert float(np.ones(layout.n_cells) @ ctrl._heel_w) == pytest.approx(28 * layout.cell_area_m2 * 1e3)


def test_unloaded_region_noise_sits_far_below_the_thresholds(device: DeviceSpec) -> None:
    """The thresholds' reason, checked on the simulator's own SP049 cell model: an unloaded
    region reads a few N, its noise sd is a small fraction of the 10 N band."""
    from framework.config.sim import InsoleModelConfig
    from hal.sim.sensors import InsoleModel

    ctrl = make(device)
    layout = insole_layout(device.foot.insole)
    sensor = InsoleModel(InsoleModelConfig(), layout.n_cells, device.foot.insole.full_scale_kpa, False,
                         np.random.default_rng(4))
    zero = np.zeros(layout.n_cells)
    scans = [sensor.scan(i / 200, zero) for i in range(2000)]
    heel = np.array([float(c @ ctrl._heel_w) for c in scans])
    fore = np.array([float(c @ ctrl._fore_w) for c in scans])
    for region in (heel, fore):
        assert 0.5 < region.mean() < 5.0
        assert region.std() < 1.0
        assert region.max() < ctrl.guard.off_n          # an unloaded region never reads loaded
        assert region.mean() + 10 * region.std() < ctrl.guard.off_n


def test_heel_first_roll_gives_heel_flat_toe_non_stance(device: DeviceSpec) -> None:
    """A heel-first roll at walking speed (0.8 s stance): the heel loads, the forefoot loads at
    0.15 s (toe strike), the heel unloads at 0.45 s (heel lift), the foot lifts off at 0.8 s."""
    g = guard_for(device)
    dt = 1 / 166
    t = np.arange(0.0, 1.0, dt)
    heel = np.interp(t, [0.0, 0.05, 0.40, 0.45], [0.0, 600.0, 300.0, 0.0])
    fore = np.interp(t, [0.10, 0.15, 0.7, 0.8], [0.0, 200.0, 700.0, 0.0])
    stance = (heel + fore > 80.0) | ((t > 0.1) & (t < 0.8))  # the estimator's 80 N foot strike
    runs = run_guard(g, rows_of(t, stance, heel + 2.0, fore + 2.0))
    assert [d for d, _ in runs] == [N, H, F, T, N]
    # toe strike: forefoot past 20 N (2 N floor); heel lift: heel below 10 N; within a tick
    assert runs[2][1] == pytest.approx(0.10 + 0.05 * 18 / 200, abs=1.01 * dt)
    assert runs[3][1] == pytest.approx(0.40 + 0.05 * (300 - 8) / 300, abs=1.01 * dt)
    assert runs[4][1] == pytest.approx(0.8, abs=dt)


def test_a_rocking_foot_keeps_one_forward_sequence(device: DeviceSpec) -> None:
    """Heel and forefoot loading in turn (the foot rocking, as in the recorded runs of the
    CoP guard, which switched back and forth with it): heel -> flat -> toe once."""
    g = guard_for(device)
    dt = 1 / 166
    t = np.arange(0.0, 0.9, dt)
    rock = 0.5 + 0.5 * np.sin(2 * np.pi * 7.0 * t)  # 7 Hz heel/forefoot exchange
    heel = np.where(t < 0.6, 500.0 * rock, 2.0)
    fore = np.where(t > 0.05, 500.0 * (1 - rock), 2.0)
    runs = run_guard(g, rows_of(t, t < 0.85, heel + 2.0, fore + 2.0))
    assert [d for d, _ in runs] == [H, F, T, N]
    assert g.switches == 4


def test_noise_inside_the_band_does_not_switch(device: DeviceSpec) -> None:
    """Forefoot load noisy around 15 N (inside the 10-20 N band): heel strike holds; then the
    heel noisy around 15 N in flat foot: flat foot holds."""
    rng = np.random.default_rng(7)
    g = guard_for(device)
    n = 2000
    t = np.arange(n) / 166
    fore = 15.0 + rng.uniform(-4.9, 4.9, n)
    for ti, f in zip(t.tolist(), fore.tolist(), strict=True):
        g.update(True, 500.0, f, ti)
    assert g.domain == H and g.switches == 1
    g.update(True, 500.0, 300.0, t[-1] + 0.01)
    assert g.domain == F
    heel = 15.0 + rng.uniform(-4.9, 4.9, n)
    for ti, h in zip((t + t[-1] + 0.1).tolist(), heel.tolist(), strict=True):
        g.update(True, h, 300.0, ti)
    assert g.domain == F and g.switches == 2


def test_touch_down_domain_and_dwell(device: DeviceSpec) -> None:
    g = guard_for(device)
    assert g.update(True, 2.0, 300.0, 0.0) == T        # toe first (a scuff or late landing)
    assert g.update(True, 300.0, 300.0, 0.5) == T      # forward only: no way back
    assert g.update(False, 2.0, 2.0, 0.6) == N
    assert g.update(True, 3.0, 2.5, 1.0) == F          # load on the midfoot only: flat
    assert g.update(False, 0.0, 0.0, 1.1) == N
    assert g.update(True, 400.0, 2.0, 2.0) == H
    assert g.update(True, 400.0, 300.0, 2.01) == H     # 10 ms < 30 ms dwell
    assert g.update(True, 400.0, 300.0, 2.031) == F
    assert g.update(True, 2.0, 300.0, 2.05) == F       # flat for less than 0.1 s: no heel lift
    assert g.update(True, 2.0, 300.0, 2.132) == T
    assert g.update(True, 2.0, math.nan, 2.2) == T     # a NaN load keeps the region's state
    assert g.update(False, math.nan, math.nan, 2.3) == N  # lift-off is the estimator's, at once


def test_heel_unloading_onto_the_midfoot_is_flat_not_toe(device: DeviceSpec) -> None:
    g = guard_for(device)
    g.update(True, 400.0, 2.0, 0.0)
    assert g.update(True, 5.0, 2.0, 0.1) == F          # heel off, forefoot not loaded: midfoot
    assert g.update(True, 5.0, 2.0, 0.5) == F          # toe roll needs the forefoot loaded
    assert g.update(True, 5.0, 50.0, 0.51) == T


def test_recorded_rubber_floor_stances(device: DeviceSpec) -> None:
    """Region loads recorded from the knee-ankle QP on the rubber floor (25 s, with the CoP
    guard of main, which re-entered sub-domains up to five times per stance: the foot rocked
    between heel and forefoot). The guard gives every stance a forward sequence, each
    sub-domain at most once, the full heel -> flat -> toe roll in the heel-first stances, and
    no switch sooner than the dwell."""
    rows = np.loadtxt(DATA / "knee_ankle_insole_regions_rubber_floor.csv", delimiter=",")
    runs = run_guard(guard_for(device), rows)
    stances = stances_of(runs)
    assert len(stances) >= 30  # stances and scuffs of 25 s
    assert_forward_only(stances)
    heel_first = [s for s in stances if s[0] == H]
    assert len(heel_first) >= 10
    assert sum(s == [H, F, T] for s in heel_first) >= 10
    inside = [b[1] - a[1] for a, b in itertools.pairwise(runs) if a[0] != N and b[0] != N]
    assert len(inside) >= 20 and min(inside) >= 0.03 - 1e-9
    # the same rows through the old rule would re-enter: the recorded foot did rock
    rocking = 0
    for i in range(1, rows.shape[0]):
        a, b = rows[i - 1], rows[i]
        if a[1] == b[1] == 0 and a[2] < 20.0 <= b[2] and b[3] > 20.0:  # heel re-loads with the forefoot down
            rocking += 1
    assert rocking >= 10


def test_an_insole_without_its_cell_map_is_refused_with_the_reason(device: DeviceSpec, gait: Gait) -> None:
    """The guard needs the cell pressures (a summary-only insole stream has none): the
    controller says so and fails, so the manager runs the fallback pair."""
    ctrl = make(device)
    assert ctrl.model is not None
    state = stance_state(ctrl.model, gait, 0.4, np.random.default_rng(2), noise=0.02)
    good = _inputs(state, device, F)
    assert good.sensors.insole is not None
    for cells, words in ((np.zeros(0), "0 cells"), (np.zeros(100), "100 cells")):
        insole = InsoleFrame(cells, 600.0, 0.0, 0.0, 0.0, good.sensors.insole.meta)
        out = ctrl.update(ControlInputs(state.t_s, good.dt_s, state,
                                        SensorFrame(state.t_s, {}, None, insole, None), {}))
        assert not out.ok and out.qp_status == QpStatus.NOT_APPLICABLE
        assert "insole cell map missing" in out.reason and words in out.reason and "needs 101" in out.reason
    out = ctrl.update(ControlInputs(state.t_s, good.dt_s, state, SensorFrame(state.t_s, {}, None, None, None), {}))
    assert not out.ok and "no insole frame" in out.reason
    assert ctrl.update(good).ok


def test_a_swing_the_controller_could_not_serve_still_ends_the_stance(device: DeviceSpec, gait: Gait) -> None:
    """Toe roll, then a whole swing without insole frames (the controller refuses every tick
    and the pair runs), then a heel strike: the new stance starts at the heel. Before, the
    guard never saw the swing and kept the old stance's toe roll for the whole next stance."""
    ctrl = make(device)
    assert ctrl.model is not None
    rng = np.random.default_rng(4)
    dt, t = 1 / 166, 0.0
    for domain in (H, F, T):  # 40 ticks each: past the dwell and the minimum flat foot
        for _ in range(40):
            st = dataclasses.replace(stance_state(ctrl.model, gait, 0.5, rng, noise=0.0), t_s=t)
            assert ctrl.update(_inputs(st, device, domain)).ok
            t += dt
    assert ctrl.last_domain == T
    for _ in range(60):
        sw = dataclasses.replace(swing_state(gait, 0.5, rng), t_s=t)
        out = ctrl.update(ControlInputs(t, dt, sw, SensorFrame(t, {}, None, None, None), {}))
        assert not out.ok and "no insole frame" in out.reason
        t += dt
    assert ctrl.last_domain == N
    st = dataclasses.replace(stance_state(ctrl.model, gait, 0.05, rng, noise=0.0), t_s=t)
    out = ctrl.update(_inputs(st, device, H))
    assert out.ok and ctrl.last_domain == H and out.contact_domain == int(H)


# ------------------------------------------------------------------ QP against the model

def _cells(device: DeviceSpec, domain: ContactDomain, fz: float) -> np.ndarray:
    """An insole map carrying ``fz`` on the heel cells (heel strike), on heel and forefoot
    cells (flat foot), on the forefoot cells (toe roll), or nowhere (non-stance)."""
    layout = insole_layout(device.foot.insole)
    frac = (layout.x_m - device.foot.insole.heel_x_m) / device.foot.insole.length_m
    mask = {H: frac < 0.3, F: (frac < 0.3) | (frac > 0.7), T: frac > 0.7, N: np.zeros_like(frac, bool)}[domain]
    cells = np.zeros(layout.n_cells)
    if mask.any():
        cells[mask] = fz / (mask.sum() * layout.cell_area_m2 * 1e3)
    return cells


def _inputs(state: EstimatedState, device: DeviceSpec | None = None,
            domain: ContactDomain | None = None) -> ControlInputs:
    """Tick inputs with an insole map: for ``domain`` (default: the estimator's stance on the
    heel and forefoot, non-stance unloaded)."""
    if device is None:
        device = load_data_file("devices", "ampro3", DeviceSpec, CONFIGS)
    if domain is None:
        domain = F if state.domain == Domain.STANCE else N
    fz = float(state.ground[1]) if math.isfinite(float(state.ground[1])) else 0.0
    insole = InsoleFrame(_cells(device, domain, fz), fz, 0.0, 0.0, 0.0, SampleMeta(state.t_s, state.t_s, 0))
    return ControlInputs(state.t_s, 1 / 166, state, SensorFrame(state.t_s, {}, None, insole, None), {})


def _check_against_model(ctrl: KneeAnkleIdClfQp, state: EstimatedState,
                         domain: ContactDomain | None = None) -> None:
    out = ctrl.update(_inputs(state, None, domain))
    assert out.ok, out.reason
    x = ctrl.last_x
    assert x is not None and ctrl.model is not None and ctrl.last_terms is not None
    model = ctrl.model
    model.compute(state.q, state.qd)
    u = x[U]
    lam = x[LAM]
    domain = ctrl.last_domain
    # forward dynamics of the model with the QP's torques and contact wrench
    gen = model.B @ u + model.J_f.T @ state.socket_wrench
    if domain != N:
        frame = {H: "heel", F: "sole", T: "toe"}[domain]
        gen += model.frame_jacobian(frame).T @ lam
        assert lam[1] == pytest.approx(state.ground[1])  # measured F_z imposed
    qdd = np.linalg.solve(model.D, gen - model.H)
    np.testing.assert_allclose(qdd, x[:5], atol=1e-6)
    jy, by, nu, v, lf, lg = ctrl.last_terms
    ydd = jy @ qdd + by
    vdot = lf + float(lg @ ydd)
    assert vdot <= -ctrl.rate * v + x[DELTA] + 1e-6
    assert out.clf_vdot == pytest.approx(vdot, rel=1e-6, abs=1e-6)
    fz = float(state.ground[1])
    cop_inside = domain != F or (ctrl._heel_x * fz + 1e-6 < -lam[2] < ctrl._toe_x * fz - 1e-6)
    if x[DELTA] < 1e-9 and np.all(np.abs(u) < ctrl.u_max - 1e-6) and cop_inside:
        # no bound active: the outputs follow nu_pd (feedback linearisation)
        _check_against_model.exact += 1  # type: ignore[attr-defined]
        np.testing.assert_allclose(ydd, nu, atol=1e-3 * max(1.0, float(np.max(np.abs(nu)))))


_check_against_model.exact = 0  # type: ignore[attr-defined]


@pytest.mark.parametrize("cop", [-0.05, 0.06, 0.17])
def test_stance_qp_is_model_consistent_and_keeps_the_clf(device: DeviceSpec, gait: Gait, cop: float) -> None:
    rng = np.random.default_rng(11)
    ctrl = make(device, torque_limit_scale=1.0)
    n = 0
    for tau in np.linspace(0.1, 0.9, 9):
        assert ctrl.model is not None
        state = stance_state(ctrl.model, gait, float(tau), rng, noise=0.02)
        fz = float(state.ground[1])
        state = EstimatedState(state.t_s, state.q, state.qd, state.domain, state.phase, state.socket_wrench,
                               np.array([math.nan, fz, -cop * fz]), True)
        ctrl.guard.reset()
        expect = H if cop < 0 else F if cop < 0.1 else T
        _check_against_model(ctrl, state, expect)
        assert ctrl.last_domain == expect
        n += 1
    assert n == 9
    assert _check_against_model.exact > 0  # type: ignore[attr-defined]


def test_swing_qp_is_model_consistent(device: DeviceSpec, gait: Gait) -> None:
    rng = np.random.default_rng(3)
    ctrl = make(device)
    for tau in np.linspace(0.05, 0.95, 10):
        _check_against_model(ctrl, swing_state(gait, float(tau), rng, noise=0.02))
        assert ctrl.last_domain == N


def test_line_contact_moment_stays_on_the_sole(device: DeviceSpec, gait: Gait) -> None:
    """Flat foot: the ground moment is a decision variable bounded to a CoP between heel and toe."""
    rng = np.random.default_rng(5)
    ctrl = make(device)
    assert ctrl.model is not None
    for tau in np.linspace(0.2, 0.6, 5):
        state = stance_state(ctrl.model, gait, float(tau), rng, noise=0.05)
        fz = float(state.ground[1])
        state = EstimatedState(0.0, state.q, state.qd, state.domain, state.phase, state.socket_wrench,
                               np.array([math.nan, fz, -0.05 * fz]), True)
        ctrl.guard.reset()
        assert ctrl.update(_inputs(state, device, F)).ok
        assert ctrl.last_x is not None
        cop = -float(ctrl.last_x[LAM][2]) / fz
        assert device.foot.heel_x_m - 1e-9 <= cop <= device.foot.toe_x_m + 1e-9


def _with_limits(device: DeviceSpec, **params: object) -> KneeAnkleIdClfQp:
    """The controller configured with the safety layer's default limits at 166 Hz."""
    ctrl = KneeAnkleIdClfQp(KneeAnkleIdClfQpConfig.model_validate({"epsilon": 0.025, **params}), "knee")
    subject = load_data_file("subjects", "subject1", SubjectSpec, CONFIGS)
    limits = joint_limits(SafetyConfig(), device, ("knee", "ankle"), 166.0)
    ctrl.configure(ControllerContext("knee", 166.0, device, subject, GAIT, limits=limits))
    return ctrl


def test_torque_window_keeps_each_tick_within_the_slew_of_the_written_torque(device: DeviceSpec,
                                                                             gait: Gait) -> None:
    """plan_within_limits (default): the QP's torques stay within what the safety layer passes
    this tick: the peak and the slew (peak / 50 ms) from the torques written last tick. Without
    the limits in the context (or with it off) the box is the peak alone."""
    rng = np.random.default_rng(9)
    ctrl = _with_limits(device)
    free = _with_limits(device, plan_within_limits=False)
    assert ctrl.model is not None
    step = ctrl.u_max / 0.05 / 166.0
    bound = 0
    for tau in np.linspace(0.1, 0.9, 9):
        state = stance_state(ctrl.model, gait, float(tau), rng, noise=0.05)
        base = _inputs(state, device, F)
        applied = {"knee": float(rng.uniform(-60, 60)), "ankle": float(rng.uniform(-100, 100))}
        inputs = ControlInputs(base.t_s, base.dt_s, state, base.sensors, {}, applied)
        ctrl.guard.reset()
        free.guard.reset()
        out, unbounded = ctrl.update(inputs), free.update(inputs)
        assert out.ok and unbounded.ok
        gap = [abs(out.torque_nm[j] - applied[j]) for j in ("knee", "ankle")]
        wanted = [abs(unbounded.torque_nm[j] - applied[j]) for j in ("knee", "ankle")]
        assert gap[0] <= step[0] * (1 + 1e-12) and gap[1] <= step[1] * (1 + 1e-12)
        if max(w - s for w, s in zip(wanted, step, strict=True)) > 1e-6:
            # the full-box QP wanted more than the drives reach: the window binds on a joint
            bound += 1
            assert any(g == pytest.approx(s, abs=1e-6) for g, s in zip(gap, step, strict=True)), (gap, step)
    assert bound >= 3 and ctrl.slew_retries == 0


@pytest.mark.parametrize("refusal", [QpStatus.MAX_ITER, QpStatus.INFEASIBLE])
def test_torque_window_the_solver_refuses_is_solved_again_on_the_full_box(device: DeviceSpec, gait: Gait,
                                                                          refusal: QpStatus) -> None:
    """A windowed problem the solver gives up on is solved again on the full box and its
    torques clamped into the window (what the safety layer would make of them), instead of
    failing. One daqp calls infeasible is first solved by daqp without its equality reduction
    (the problem is feasible: qdd is free), on the same window."""
    ctrl = _with_limits(device)
    assert ctrl.model is not None
    state = stance_state(ctrl.model, gait, 0.4, np.random.default_rng(3), noise=0.02)
    base = _inputs(state, device, F)
    inputs = ControlInputs(base.t_s, base.dt_s, state, base.sensors, {}, {"knee": 0.0, "ankle": 0.0})
    real = ctrl.backend.solve_buffers
    boxes: list[tuple[float, float]] = []

    def narrow_refused(h: np.ndarray, f: np.ndarray, x0: np.ndarray) -> QpResult:
        buf = ctrl.backend.buffers
        assert buf is not None
        boxes.append((float(buf.lb[U][1]), float(buf.ub[U][1])))
        if buf.ub[U][1] < ctrl.u_max[1]:
            return QpResult(None, refusal, 0, 0.0)
        return real(h, f, x0)

    ctrl.backend.solve_buffers = narrow_refused  # type: ignore[method-assign]
    out = ctrl.update(inputs)
    assert out.ok
    step = float(ctrl.u_max[1] / 0.05 / 166.0)
    if refusal == QpStatus.MAX_ITER:
        assert ctrl.slew_retries == 1 and ctrl.numeric_retries == 0
        assert boxes == [(pytest.approx(-step), pytest.approx(step)), (-ctrl.u_max[1], ctrl.u_max[1])]
    else:
        assert ctrl.slew_retries == 0 and ctrl.numeric_retries == 1
        assert boxes == [(pytest.approx(-step), pytest.approx(step))]
    assert abs(out.torque_nm["ankle"]) <= step * (1 + 1e-12)


# ------------------------------------------------------------------ manager: claim and fallback pair

def _manager_and_state(gait: Gait) -> tuple[ControllerManager, KneeAnkleIdClfQp, EstimatedState]:
    config = load_config(CONFIGS / "sim_knee_ankle_rubber_floor.yaml", [])
    manager = ControllerManager(config, default_registry())
    main = manager.slots["ankle"].active
    assert isinstance(main, KneeAnkleIdClfQp)
    assert main.model is not None
    state = stance_state(main.model, gait, 0.4, np.random.default_rng(2), noise=0.02)
    manager.activate(state)
    return manager, main, state


def _pair(device: DeviceSpec, base: ControlInputs, knee_needs_load_cell: bool = True) -> tuple[float, float]:
    """The fallback pair computed independently: ankle PD first, then the knee controller
    with that ankle torque known (the knee QP, or its model-free PD fallback)."""
    subject = load_data_file("subjects", "subject1", SubjectSpec, CONFIGS)
    pd = AnkleSetpointPD(AnkleSetpointPDConfig(), "ankle")
    pd.configure(ControllerContext("ankle", 166.0, device, subject, GAIT))
    u_ankle = pd.update(base).torque_nm["ankle"]
    knee_ctx = ControllerContext("knee", 166.0, device, subject, GAIT)
    knee: IdClfQp | TrajectoryPD = (IdClfQp(IdClfQpConfig(epsilon=0.025), "knee") if knee_needs_load_cell
                                    else TrajectoryPD(TrajectoryPD.Config.model_validate({}), "knee"))
    knee.configure(knee_ctx)
    knee.activate(base.state)
    inputs = ControlInputs(base.t_s, base.dt_s, base.state, base.sensors, {"ankle": u_ankle})
    return knee.update(inputs).torque_nm["knee"], u_ankle


def test_fallback_to_the_knee_qp_and_ankle_pd_pair_on_qp_failure(device: DeviceSpec, gait: Gait) -> None:
    manager, main, state = _manager_and_state(gait)
    assert manager.joint_names() == ("knee", "ankle")
    base = _inputs(state)
    ok = manager.update(base, frozenset())
    assert ok.fallback_slots == set() and set(ok.torques) == {"knee", "ankle"}
    assert ok.outputs["ankle"].contact_domain in (int(H), int(F), int(T))
    assert "knee" not in ok.outputs  # the knee slot stands by

    def failing(h: object, f: object, x0: object) -> QpResult:  # injected solver failure (not retried)
        return QpResult(None, QpStatus.FAILED, 0, 0.0)

    main.backend.solve_buffers = failing  # type: ignore[method-assign]
    dec = manager.update(base, frozenset())
    assert dec.fallback_slots == {"ankle"} and dec.failed_slots == {"ankle"}
    u_knee, u_ankle = _pair(device, base)
    assert dec.torques["ankle"] == pytest.approx(u_ankle, abs=1e-9)
    assert dec.torques["knee"] == pytest.approx(u_knee, abs=1e-6)
    assert dec.outputs["ankle"].qp_status == QpStatus.SOLVED  # the knee QP's internals are recorded
    assert [e.kind for e in manager.drain_events()].count("fallback") == 1
    # the QP recovers: back in control of both joints, the knee slot on standby again
    del main.backend.solve_buffers
    back = manager.update(base, frozenset())
    assert back.fallback_slots == set() and "knee" not in back.outputs
    assert "fallback_cleared" in [e.kind for e in manager.drain_events()]


def test_load_cell_loss_falls_to_the_pair_and_the_knee_qps_own_fallback(device: DeviceSpec, gait: Gait) -> None:
    """Both QPs need the load cell: the ankle PD and the knee's model-free PD take over."""
    manager, _, state = _manager_and_state(gait)
    base = _inputs(state)
    dec = manager.update(base, frozenset({"load_cell"}))
    assert dec.fallback_slots == {"ankle", "knee"}
    assert dec.failed_slots == set()  # unusable inputs, not a failure of either controller
    u_knee, u_ankle = _pair(device, base, knee_needs_load_cell=False)
    assert dec.torques["ankle"] == pytest.approx(u_ankle, abs=1e-9)
    assert dec.torques["knee"] == pytest.approx(u_knee, abs=1e-9)
    assert math.isfinite(u_knee) and abs(u_knee) > 0.0
    details = [e.detail for e in manager.drain_events() if e.kind == "fallback"]
    assert len(details) == 2 and all("load_cell" in d for d in details)


def test_two_single_joint_claims_still_rejected() -> None:
    config = load_config(CONFIGS / "sim_knee_ankle_rubber_floor.yaml",
                         ["controllers.ankle.type=joint_pd", "controllers.ankle.params={joint: knee}",
                          "controllers.ankle.alternatives=[]"])
    with pytest.raises(ControllerLoadError, match="claimed by"):
        ControllerManager(config, default_registry())


# ------------------------------------------------------------------ config errors

@pytest.mark.parametrize(("override", "field", "words"), [
    ("controllers.ankle.params.heel_region_fraction=0.8", "controllers.ankle.params",
     "must be below forefoot_region_fraction"),
    ("controllers.ankle.params.region_off_n=25", "controllers.ankle.params", "must be below region_on_n"),
    ("controllers.ankle.params.clf_mode=cost", "controllers.ankle.params", "clf_mode 'constraint' only"),
    ("controllers.ankle.params.region_on_n=-1", "region_on_n", "greater than or equal"),
    ("controllers.ankle.params.min_flat_s=2", "min_flat_s", "less than or equal"),
    ("controllers.ankle.params.heel_toe=1", "controllers.ankle.params.heel_toe", "unknown key"),
])
def test_config_errors_name_the_field(override: str, field: str, words: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(CONFIGS / "sim_knee_ankle_rubber_floor.yaml", [override])
    text = str(info.value)
    assert field in text and words in text, text


@pytest.mark.parametrize(("override", "words"), [
    ("controllers.ankle.params.heel_region_fraction=0.0", "heel_region_fraction (0.0) leaves no insole cell"),
    ("controllers.ankle.params.forefoot_region_fraction=1.0", "forefoot_region_fraction (1.0) leaves no insole cell"),
])
def test_a_region_without_cells_is_refused_at_load(override: str, words: str) -> None:
    """Valid fractions on their own, but a region with no cell is never loaded and its domain
    never comes: the manager refuses to build, naming the slot, the plugin and the field."""
    config = load_config(CONFIGS / "sim_knee_ankle_rubber_floor.yaml", [override])
    with pytest.raises(ControllerLoadError) as info:
        ControllerManager(config, default_registry())
    text = str(info.value)
    assert "controllers.ankle (knee_ankle_id_clf_qp)" in text and words in text, text


@pytest.mark.parametrize("terrain", ["rubber_floor", "track", "grass", "sidewalk"])
def test_shipped_configs_load(terrain: str) -> None:
    config = load_config(CONFIGS / f"sim_knee_ankle_{terrain}.yaml", [])
    slots = config.controllers.slots
    assert slots["ankle"].type == "knee_ankle_id_clf_qp" and slots["knee"].type == "id_clf_qp"
    assert slots["ankle"].params["epsilon"] == slots["knee"].params["epsilon"] == 0.025
    assert config.sim.terrain == terrain


def test_an_infeasible_qp_the_retry_cannot_rescue_falls_to_the_pair(device: DeviceSpec, gait: Gait,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Reduction reports infeasible, the retry without the reduction finds nothing either:
    the controller fails the tick and the pair takes over in it (the retry counted once)."""
    from plugins import knee_ankle_id_clf_qp as module

    manager, main, state = _manager_and_state(gait)
    base = _inputs(state)
    assert manager.update(base, frozenset()).fallback_slots == set()

    def infeasible(h: object, f: object, x0: object) -> QpResult:
        return QpResult(None, QpStatus.INFEASIBLE, 3, 0.0)

    retried: list[int] = []

    def retry_fails(buf: object, h: object, f: object) -> tuple[None, int]:
        retried.append(1)
        return None, 2

    main.backend.solve_buffers = infeasible  # type: ignore[method-assign]
    monkeypatch.setattr(module, "daqp_without_reduction", retry_fails)
    before = main.numeric_retries
    dec = manager.update(base, frozenset())
    assert retried == [1] and main.numeric_retries == before + 1
    assert dec.fallback_slots == {"ankle"} and dec.failed_slots == {"ankle"}
    u_knee, u_ankle = _pair(device, base)
    assert dec.torques["ankle"] == pytest.approx(u_ankle, abs=1e-9)
    assert dec.torques["knee"] == pytest.approx(u_knee, abs=1e-6)
