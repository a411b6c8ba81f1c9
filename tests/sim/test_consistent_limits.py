"""Consistent limits (issue 12 item 6): walking normally on each terrain triggers no safety
action (docs/decisions/walking.md, "Consistent limits" and its passes). Seed 1, 15 s, epsilon
0.025, default configs: 0 safety events on the rubber floor, track, grass and sidewalk. Before
(rate_limited / joint_limit events): 45 / 11, 37 / 11, 31 / 11, 43 / 11.

- rate_limited, knee and ankle: the controllers now get the safety layer's limits and plan
  within them ("one set of limits", framework/limits.py): the QP's torque box and the PDs'
  saturation are this tick's slew window, so the steps at touchdown, lift-off and the phase
  clips are taken over two or three ticks by the controller itself, not clipped by the safety
  layer (walking.md, fourth pass, for the steps' decomposition).
- joint_limit, every stride: with the previous ankle law (``stance_law: bandwidth``) the late-
  stance load pushed the ankle to 0.36 rad, past the 0.35 rad stop minus the 0.03 margin (the
  gait asks 0.235). The default ankle is now the human impedance where it was measured
  (quasi-stiffness from foot flat, bandwidth gains in loading response: sixth pass), with a
  swing set-point a rigid foot can follow (``rigid_foot``: no pre-swing plantarflexion in the
  air, fifth pass) and the stance torque bounded by what the ground load can react
  (``ground_bound``): ankle peak 0.22-0.28 rad, no joint-limit event, no extra toe scuffs.

The contrast test at the end runs the previous ankle law and sees its joint-limit events, so
the walking test is known to be able to fail."""

from __future__ import annotations

import collections
import math
from pathlib import Path

import numpy as np
import pytest

from framework.config.device import DeviceSpec
from framework.config.estimation import EstimationConfig
from framework.config.loader import load_config
from framework.config.subject import SubjectSpec
from framework.controller import ControlInputs, ControllerContext
from framework.estimation import Estimator
from framework.insole import insole_layout
from framework.signals import (
    Domain,
    EstimatedState,
    InsoleFrame,
    JointState,
    SampleMeta,
    SensorFrame,
)
from framework.trial.executors import SAFETY_KINDS, simulate
from plugins.ankle_setpoint_pd import (
    AnkleSetpointPD,
    AnkleSetpointPDConfig,
    ankle_inertia,
    controlled_dorsiflexion_onset,
)

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


@pytest.mark.slow
@pytest.mark.parametrize("terrain", ["rubber_floor", "track", "grass", "sidewalk"])
def test_normal_walking_triggers_no_safety_action(terrain: str) -> None:
    config = load_config(CONFIGS / f"sim_{terrain}.yaml", [
        "duration_s=15", "scheduler.realtime=false", "dashboard.enabled=false", "recording.enabled=false",
        f"telemetry.name=test_limits_{terrain}", "telemetry.capacity=4096",
        "controllers.knee.params.epsilon=0.025"])
    _, events, _ = simulate(config)
    assert not [e for e in events if e["kind"] == "fall"], "the walk itself must succeed"
    actions = collections.Counter(e["kind"] for e in events if e["kind"] in SAFETY_KINDS)
    assert not actions, dict(actions)


# ----------------------------------------------------------------- the causes, piece by piece

GAIT = str(CONFIGS / "gaits" / "normative.yaml")


def _ankle(device: DeviceSpec, subject: SubjectSpec, **params: object) -> AnkleSetpointPD:
    pd = AnkleSetpointPD(AnkleSetpointPDConfig.model_validate(params), "ankle")
    pd.configure(ControllerContext("ankle", 166.0, device, subject, GAIT))
    return pd


def _stance_state(ankle: float, tau: float, velocity: float = 0.0) -> ControlInputs:
    q = np.array([0.0, 0.0, 0.0, 0.2, ankle])
    qd = np.array([0.0, 0.0, 0.0, 0.0, velocity])
    st = EstimatedState(0.0, q, qd, Domain.STANCE, tau, np.zeros(3), np.zeros(3), True)
    return ControlInputs(0.0, 1.0 / 166.0, st, SensorFrame(0.0, {}, None, None, None), {})


def test_quasi_stiffness_ankle_gains_and_set_point(device: DeviceSpec, subject: SubjectSpec) -> None:
    """Stance gains are the published per-kg human ankle stiffness and damping times the
    subject's mass; the set-point follows the gait to its minimum after heel strike (onset of
    controlled dorsiflexion), holds that angle to peak dorsiflexion, and returns to the gait's
    angle at the end of stance (the swing curve's first angle: no step at lift-off)."""
    pd = _ankle(device, subject, stance_law="quasi_stiffness", ground_bound=False)
    assert pd.gains_stance == pytest.approx((5.43 * 62.0, 0.080 * 62.0))
    assert pd.gait is not None
    curve = pd.gait.curve(Domain.STANCE, "ankle")
    taus = np.linspace(0.0, 1.0, 1001)
    values = np.array([curve.value(float(t)) for t in taus])
    first_half = taus <= 0.5
    assert pd.hold_rad == pytest.approx(values[first_half].min(), abs=1e-6)
    assert 0.05 < pd.hold_from_tau < 0.25 and -0.06 < pd.hold_rad < -0.01
    assert pd.peak_rad == pytest.approx(values.max(), abs=1e-6) and 0.6 < pd.peak_tau < 0.9
    assert pd.setpoint(Domain.STANCE, 0.02) == pytest.approx(curve.value(0.02))
    for tau in (pd.hold_from_tau, 0.4, pd.peak_tau - 1e-9):
        assert pd.setpoint(Domain.STANCE, tau) == pytest.approx(pd.hold_rad, abs=1e-6)
    assert pd.setpoint(Domain.STANCE, pd.peak_tau + 1e-6) == pytest.approx(pd.hold_rad, abs=1e-4)
    swing_start = pd.gait.curve(Domain.NON_STANCE, "ankle").value(0.0)
    assert pd.setpoint(Domain.STANCE, 1.0) == pytest.approx(curve.value(1.0)) == pytest.approx(swing_start, abs=1e-6)
    # a moment M on the ankle at theta_0 + M / K is balanced by the spring alone
    kp = pd.gains_stance[0]
    out = pd.update(_stance_state(pd.hold_rad + 90.0 / kp, 0.5)).torque_nm["ankle"]
    assert out == pytest.approx(-90.0, abs=1e-9)


def test_bandwidth_law_is_unchanged(device: DeviceSpec, subject: SubjectSpec) -> None:
    default = _ankle(device, subject).config
    assert (default.stance_law, default.loading_gains, default.swing_setpoint, default.ground_bound) == (
        "quasi_stiffness", "bandwidth", "rigid_foot", True)  # the defaults of the sixth pass
    pd = _ankle(device, subject, stance_law="bandwidth")
    j = ankle_inertia(device)
    assert pd.gains_stance == pytest.approx((j * 25.0**2, 2.0 * j * 25.0))
    assert pd.setpoint(Domain.STANCE, 0.5) == pytest.approx(pd.gait.curve(Domain.STANCE, "ankle").value(0.5))  # type: ignore[union-attr]


def test_onset_search_rejects_a_curve_without_a_minimum(device: DeviceSpec, subject: SubjectSpec) -> None:
    pd = _ankle(device, subject)
    assert pd.gait is not None
    with pytest.raises(ValueError, match="controlled dorsiflexion"):
        controlled_dorsiflexion_onset(pd.gait, search_to=0.05)  # still falling at 5 % of stance


def _strike_tick(signal: str, device: DeviceSpec, total_n: float) -> int | None:
    """Scans of ``total_n`` after zero load until the estimator says stance (None: never)."""
    est = Estimator(device, GAIT, 166.0, EstimationConfig(contact_signal=signal, min_domain_s=0.0))
    layout = insole_layout(device.foot.insole)
    zero = np.zeros(layout.n_cells)
    load = np.full(layout.n_cells, total_n / (layout.n_cells * layout.cell_area_m2) / 1000.0)
    t = 0.0
    for seq in range(8):
        cells = zero if seq < 3 else load
        joints = {"knee": JointState("knee", 0.3, 0.0, 0.0, SampleMeta(t, t, seq)),
                  "ankle": JointState("ankle", 0.0, 0.0, 0.0, SampleMeta(t, t, seq))}
        ins = InsoleFrame(cells, 0.0, 0.0, 0.0, 0.0, SampleMeta(t, t, seq))
        st = est.update(SensorFrame(t, joints, None, ins, None))
        if st.domain == Domain.STANCE:
            return seq - 3
        t += 1.0 / 166.0
    return None


def test_contact_on_the_raw_insole_sum_switches_a_scan_earlier(device: DeviceSpec) -> None:
    """A 200 N step (above the 80 N threshold): the raw cell sum switches on the first loaded
    scan; the 3-scan moving average (67 N after one scan) only on the second. A 100 N step
    passes the threshold raw at once and averaged only on the third scan."""
    assert _strike_tick("raw", device, 200.0) == 0
    assert _strike_tick("filtered", device, 200.0) == 1
    assert _strike_tick("raw", device, 100.0) == 0
    assert _strike_tick("filtered", device, 100.0) == 2
    assert _strike_tick("raw", device, 60.0) is None  # below the threshold: no stance either way


def _domains(device: DeviceSpec, guard: bool, pattern: list[tuple[float, float]]) -> list[tuple[float, Domain]]:
    """Feed (insole load in N, seconds) segments at 166 Hz; (t, domain) per tick."""
    est = Estimator(device, GAIT, 166.0, EstimationConfig(pre_swing_guard=guard))
    layout = insole_layout(device.foot.insole)
    out: list[tuple[float, Domain]] = []
    t, seq, dt = 0.0, 0, 1.0 / 166.0
    for load, seconds in pattern:
        cells = np.full(layout.n_cells, load / (layout.n_cells * layout.cell_area_m2) / 1000.0)
        for _ in range(round(seconds / dt)):
            joints = {"knee": JointState("knee", 0.3, 0.0, 0.0, SampleMeta(t, t, seq)),
                      "ankle": JointState("ankle", 0.0, 0.0, 0.0, SampleMeta(t, t, seq))}
            st = est.update(SensorFrame(t, joints, None, InsoleFrame(cells, 0.0, 0.0, 0.0, 0.0,
                                                                      SampleMeta(t, t, seq)), None))
            out.append((t, st.domain))
            t += dt
            seq += 1
    return out


def test_pre_swing_guard_ignores_the_trailing_toe_only(device: DeviceSpec) -> None:
    """The gait's non-stance starts at the detected lift-off (55 % of the cycle), the normative
    toe-off is at 60 %: the first 11 % of non-stance (~73 ms after a 0.8 s stance) is pre-swing.
    A 200 N load rising 60 ms after lift-off and lasting 90 ms (past the window) is the trailing
    toe: with the guard no stance at all; without it, a stance. A strike 0.4 s after lift-off
    is a stance either way."""
    toe = [(600.0, 0.8), (0.0, 0.06), (200.0, 0.09), (0.0, 0.3)]
    strike = [*toe, (600.0, 0.2)]
    lift_off = next(t for t, d in _domains(device, True, toe) if d == Domain.NON_STANCE)
    assert lift_off == pytest.approx(0.8, abs=0.03)
    for guard in (True, False):
        ticks = _domains(device, guard, strike)
        toe_window = [d for t, d in ticks if lift_off + 0.02 < t < lift_off + 0.35]
        assert (Domain.STANCE in toe_window) is (not guard), guard
        assert ticks[-1][1] == Domain.STANCE  # the real strike
    assert EstimationConfig().pre_swing_guard is True  # on by default (walking.md, third pass)


def test_pre_swing_guard_never_swallows_a_stance(device: DeviceSpec) -> None:
    """A load that rises in pre-swing and runs straight into a landing without dipping below
    the lift-off threshold (an early strike, a dragged toe) is ignored at most for the window
    plus a scuff's length; after that the foot is on the ground. Without the bound this
    0.7 s of 600 N gave no stance tick at all."""
    pattern = [(600.0, 0.8), (0.0, 0.06), (200.0, 0.1), (600.0, 0.7)]
    guarded, plain = (_domains(device, guard, pattern) for guard in (True, False))
    landing_start = 0.8 + 0.06
    stance_guarded = sum(1 for t, d in guarded if t > landing_start and d == Domain.STANCE)
    stance_plain = sum(1 for t, d in plain if t > landing_start and d == Domain.STANCE)
    assert stance_plain >= 120  # the 0.8 s landing, seen without the guard
    est = Estimator(device, GAIT, 166.0, EstimationConfig())
    assert est.gait is not None
    bound_s = est._pre_swing_fraction * est.gait.phase.non_stance_duration_s + est._scuff_s
    # the guard may hide the first window + scuff of it, never more (one tick of slack)
    assert stance_guarded >= stance_plain - round(bound_s * 166.0) - 2
    assert stance_guarded > 0.5 * stance_plain


@pytest.mark.parametrize(("params", "words"), [
    ({"stance_law": "bandwidth", "stance_stiffness_nm_rad_kg": 6.0},
     "stance_stiffness_nm_rad_kg has no effect with stance_law 'bandwidth'"),
    ({"stance_law": "quasi_stiffness", "loading_gains": "stance_law", "bandwidth_stance_rad_s": 30.0},
     "bandwidth_stance_rad_s has no effect with stance_law 'quasi_stiffness'"),
])
def test_a_setting_of_the_law_not_in_use_is_refused(params: dict[str, object], words: str) -> None:
    with pytest.raises(ValueError, match=words):
        AnkleSetpointPD.from_params(params, "ankle")
    both = {"stance_law": "quasi_stiffness", "stance_stiffness_nm_rad_kg": 6.0}
    assert AnkleSetpointPD.from_params(both, "ankle").config.stance_stiffness_nm_rad_kg == 6.0


def _swing_tick(pd: AnkleSetpointPD, domain: Domain, ankle: float, tau: float) -> tuple[float, float]:
    q = np.array([0.0, 0.0, 0.0, 0.5, ankle])
    st = EstimatedState(0.0, q, np.zeros(5), domain, tau, np.zeros(3), np.zeros(3), True)
    out = pd.update(ControlInputs(0.0, 1.0 / 166.0, st, SensorFrame(0.0, {}, None, None, None), {}))
    return out.desired_rad["ankle"], out.torque_nm["ankle"]


def test_rigid_foot_swing_holds_the_lift_off_angle(device: DeviceSpec, subject: SubjectSpec) -> None:
    """walking.md, fifth pass: after lift-off the set-point does not plantarflex below the angle
    the foot left the ground at until the swing curve, past its minimum (-0.23 rad, the
    human's pre-swing push-off), comes back up to it; then it follows the curve to heel strike."""
    pd = _ankle(device, subject, stance_law="quasi_stiffness", swing_setpoint="rigid_foot")
    assert pd.gait is not None
    curve = pd.gait.curve(Domain.NON_STANCE, "ankle")
    taus = np.linspace(0.0, 1.0, 1001)
    values = np.array([curve.value(float(t)) for t in taus])
    i_min = int(np.argmin(values))
    assert values[i_min] < -0.2 and 0.1 < taus[i_min] < 0.3  # the pre-swing plantarflexion
    peak = float(values[i_min:].max())
    assert pd.swing_peak_rad == pytest.approx(peak, abs=1e-5)
    for lift_off in (0.0, 0.04, 0.16, 0.31):
        _swing_tick(pd, Domain.STANCE, lift_off, 0.95)
        first, torque = _swing_tick(pd, Domain.NON_STANCE, lift_off, 0.0)
        hold = min(lift_off, peak)
        assert pd.swing_hold_rad == pytest.approx(hold)
        # the first swing tick asks nothing of a foot at rest where it left the ground
        # (or pulls a foot beyond the curve's peak back towards it)
        assert first == pytest.approx(max(hold, values[0]))
        assert torque == pytest.approx(pd.gains_swing[0] * (first - lift_off))
        sp = np.array([pd.setpoint(Domain.NON_STANCE, float(t)) for t in taus])
        rejoin = pd.swing_rejoin_tau
        assert taus[i_min] < rejoin <= taus[i_min:][np.argmax(values[i_min:])] + 1e-3
        before = taus < rejoin
        assert np.all(sp[before] >= hold - 1e-12)  # never plantarflexed below the hold
        assert np.allclose(sp[before], np.maximum(values[before], hold))
        assert np.allclose(sp[~before], values[~before])
        assert np.max(np.abs(np.diff(sp))) < 0.01  # continuous: no step where the curve is rejoined
        assert sp[-1] == pytest.approx(pd.gait.curve(Domain.STANCE, "ankle").value(0.0), abs=1e-6)
    # a later stance releases the hold; the swing after it holds its own lift-off angle
    _swing_tick(pd, Domain.STANCE, 0.1, 0.5)
    assert pd.swing_hold_rad == -math.inf
    assert pd.setpoint(Domain.NON_STANCE, 0.2) == pytest.approx(curve.value(0.2))


def test_rigid_foot_swing_without_a_lift_off_follows_the_curve(device: DeviceSpec, subject: SubjectSpec) -> None:
    """Taking over mid-swing (a fallback) or starting in swing: no lift-off was seen, so there
    is no angle to hold. ``swing_setpoint: gait`` never holds."""
    pd = _ankle(device, subject, swing_setpoint="rigid_foot")
    assert pd.gait is not None
    curve = pd.gait.curve(Domain.NON_STANCE, "ankle")
    assert _swing_tick(pd, Domain.NON_STANCE, 0.2, 0.2)[0] == pytest.approx(curve.value(0.2))
    _swing_tick(pd, Domain.STANCE, 0.2, 0.95)
    q = np.array([0.0, 0.0, 0.0, 0.5, 0.2])
    pd.activate(EstimatedState(0.0, q, np.zeros(5), Domain.NON_STANCE, 0.1, np.zeros(3), np.zeros(3), True))
    assert _swing_tick(pd, Domain.NON_STANCE, 0.2, 0.2)[0] == pytest.approx(curve.value(0.2))
    plain = _ankle(device, subject, swing_setpoint="gait")
    _swing_tick(plain, Domain.STANCE, 0.2, 0.95)
    assert _swing_tick(plain, Domain.NON_STANCE, 0.2, 0.2)[0] == pytest.approx(curve.value(0.2))


def test_ground_bound_keeps_the_stance_torque_to_what_the_load_can_react(device: DeviceSpec,
                                                                          subject: SubjectSpec) -> None:
    """walking.md, fifth pass addendum: with the load's centre of pressure between the sole's
    heel (-0.06 m) and toe (+0.19 m) contact points the ground reacts ankle moments in
    [-Fz toe_x, -Fz heel_x]; the stance command stays inside, and with the load gone it is 0
    (no push-off moment spinning an unloaded foot). No insole force (NaN): no bound."""
    pd = _ankle(device, subject, stance_law="quasi_stiffness", ground_bound=True)
    assert (pd.heel_x_m, pd.toe_x_m) == (device.foot.heel_x_m, device.foot.toe_x_m) == (-0.06, 0.19)
    assert pd.ground_reaction_bound(-200.0, 500.0) == pytest.approx(-95.0)
    assert pd.ground_reaction_bound(50.0, 500.0) == pytest.approx(30.0)
    assert pd.ground_reaction_bound(-20.0, 500.0) == -20.0
    assert pd.ground_reaction_bound(-20.0, -5.0) == 0.0
    assert pd.ground_reaction_bound(-20.0, math.nan) == -20.0

    def stance_torque(ankle: float, fz: float) -> float:
        q = np.array([0.0, 0.0, 0.0, 0.2, ankle])
        st = EstimatedState(0.0, q, np.zeros(5), Domain.STANCE, 0.5, np.zeros(3), np.array([math.nan, fz, 0.0]),
                            True)
        return pd.update(ControlInputs(0.0, 1.0 / 166.0, st, SensorFrame(0.0, {}, None, None, None),
                                       {})).torque_nm["ankle"]

    # the spring's -0.2 rad x 336.7 N m/rad = -67 N m: all of it under 600 N, 7.6 N m under 40 N
    wound = pd.hold_rad + 0.2
    assert stance_torque(wound, 600.0) == pytest.approx(-pd.gains_stance[0] * 0.2)
    assert stance_torque(wound, 40.0) == pytest.approx(-40.0 * 0.19)
    off = _ankle(device, subject, ground_bound=False)
    assert stance_torque(wound, 40.0) == pytest.approx(-40.0 * 0.19)  # pd is the bounded one
    assert off.update(ControlInputs(0.0, 1.0 / 166.0, EstimatedState(
        0.0, np.array([0.0, 0.0, 0.0, 0.2, wound]), np.zeros(5), Domain.STANCE, 0.5, np.zeros(3),
        np.array([math.nan, 40.0, 0.0]), True), SensorFrame(0.0, {}, None, None, None), {})
    ).torque_nm["ankle"] == pytest.approx(-pd.gains_stance[0] * 0.2)  # unbounded without it
    assert _ankle(device, subject).config.ground_bound is True  # the default (sixth pass)


@pytest.mark.slow
def test_the_previous_ankle_law_passes_its_soft_limit() -> None:
    """The contrast to the walking test: the previous ankle (``stance_law: bandwidth``, the
    swing curve throughout, no ground bound), 15 s on the rubber floor at epsilon 0.025: the
    late-stance load pushes the ankle past its soft limit every stride (measured: 11 joint-limit
    events, peak 0.36 rad, foot leaving the ground at 0.30 rad), where the default ankle stays
    below it (peak 0.275 rad, lift-off at 0.19 rad, no event)."""
    runs = {}
    for name, ankle in (("previous", ["controllers.ankle.params.stance_law=bandwidth",
                                      "controllers.ankle.params.swing_setpoint=gait",
                                      "controllers.ankle.params.ground_bound=false"]),
                        ("default", [])):
        config = load_config(CONFIGS / "sim_rubber_floor.yaml", [
            "duration_s=15", "scheduler.realtime=false", "dashboard.enabled=false", "recording.enabled=false",
            f"telemetry.name=test_limits_ankle_{name}", "telemetry.capacity=4096",
            "controllers.knee.params.epsilon=0.025", *ankle])
        ticks, events, _ = simulate(config)
        assert not [e for e in events if e["kind"] == "fall"]
        ankle_q = ticks["joint_pos_rad"][:, 1]
        domain = ticks["domain"].astype(int)
        lift_off = np.nonzero((domain[1:] == int(Domain.NON_STANCE)) & (domain[:-1] == int(Domain.STANCE)))[0] + 1
        assert len(lift_off) >= 8
        kinds = collections.Counter(e["kind"] for e in events if e["kind"] in SAFETY_KINDS)
        runs[name] = (kinds, float(ankle_q.max()), float(np.median(ankle_q[lift_off])))
    soft_max = config.device.joints.ankle.position_max_rad - config.safety.joint_limit_margin_rad
    previous, default = runs["previous"], runs["default"]
    assert previous[0]["joint_limit"] >= 8 and previous[1] > soft_max, previous
    assert not default[0] and default[1] < soft_max - 0.02, default
    assert default[2] < previous[2] - 0.05  # the foot leaves the ground less dorsiflexed


def test_loading_gains_apply_the_published_impedance_from_foot_flat_only(device: DeviceSpec,
                                                                         subject: SubjectSpec) -> None:
    """walking.md, sixth pass: with ``loading_gains: bandwidth`` the quasi-stiffness ankle uses
    the bandwidth law's gains from heel strike to the onset of controlled dorsiflexion (foot
    flat) and the published human impedance after it; ``stance_law`` (the fifth pass) uses the
    human impedance from heel strike on. The set-point is the same either way."""
    split = _ankle(device, subject, stance_law="quasi_stiffness", loading_gains="bandwidth", ground_bound=False)
    whole = _ankle(device, subject, stance_law="quasi_stiffness", loading_gains="stance_law", ground_bound=False)
    j = ankle_inertia(device)
    bandwidth = (j * 25.0**2, 2.0 * j * 25.0)
    assert split.gains_loading == pytest.approx(bandwidth)
    assert split.gains_stance == whole.gains_stance == whole.gains_loading == pytest.approx((5.43 * 62.0, 0.080 * 62.0))
    # one state in loading response, one in controlled dorsiflexion: 0.05 rad off the set-point, moving at 1 rad/s
    for tau, gains in ((0.5 * split.hold_from_tau, split.gains_loading), (0.5, split.gains_stance)):
        target = split.setpoint(Domain.STANCE, tau)
        assert target == pytest.approx(whole.setpoint(Domain.STANCE, tau))
        out = split.update(_stance_state(target - 0.05, tau, velocity=1.0)).torque_nm["ankle"]
        kp, kd = gains
        assert out == pytest.approx(kp * 0.05 - kd * 1.0, rel=1e-9)
    with pytest.raises(ValueError, match="loading_gains has no effect with stance_law 'bandwidth'"):
        AnkleSetpointPD.from_params({"stance_law": "bandwidth", "loading_gains": "bandwidth"}, "ankle")
    # the bandwidth rate is a setting of the loading-response gains now, not refused
    assert AnkleSetpointPD.from_params({"stance_law": "quasi_stiffness", "loading_gains": "bandwidth",
                                        "bandwidth_stance_rad_s": 30.0}, "ankle").config.bandwidth_stance_rad_s == 30.0


@pytest.mark.parametrize("gait_name", ["optimized_subject1", "optimized_subject2", "optimized_subject1_second_pass"])
def test_the_default_law_refuses_a_gait_with_no_loading_response(device: DeviceSpec, subject: SubjectSpec,
                                                                 gait_name: str) -> None:
    """A flat-foot gait (the HZD optimiser's) has its stance ankle minimum at heel strike: the
    quasi-stiffness law would hold the strike angle all stance, so configure refuses it and
    names the way out; the bandwidth law takes it; the normative gait has its onset at 13 %."""
    path = str(CONFIGS / "gaits" / f"{gait_name}.yaml")
    law = AnkleSetpointPD(AnkleSetpointPDConfig(), "ankle")
    with pytest.raises(ValueError, match=r"rises from heel strike.*use stance_law: bandwidth"):
        law.configure(ControllerContext("ankle", 166.0, device, subject, path))
    previous = AnkleSetpointPD(AnkleSetpointPDConfig(stance_law="bandwidth"), "ankle")
    previous.configure(ControllerContext("ankle", 166.0, device, subject, path))
    assert previous.gains_stance[0] > 0.0
    normative = _ankle(device, subject)
    assert 0.1 < normative.hold_from_tau < 0.16


def test_no_lift_off_is_inferred_across_an_invalid_state(device: DeviceSpec, subject: SubjectSpec) -> None:
    """Stance, then invalid states across the switch, then swing: the first valid swing tick is
    not a lift-off (its angle is a mid-swing angle), so the swing set-point is the curve's."""
    pd = _ankle(device, subject, ground_bound=False)
    pd.update(_stance_state(0.15, 0.9))
    q = np.array([0.0, 0.0, 0.0, 0.9, 0.3])
    bad = EstimatedState(0.0, q, np.zeros(5), Domain.NON_STANCE, 0.2, np.zeros(3), np.zeros(3), False, False, "gap")
    assert not pd.update(ControlInputs(0.0, 1.0 / 166.0, bad, SensorFrame(0.0, {}, None, None, None), {})).ok
    swing = EstimatedState(0.0, q, np.zeros(5), Domain.NON_STANCE, 0.3, np.zeros(3), np.zeros(3), False, True)
    out = pd.update(ControlInputs(0.0, 1.0 / 166.0, swing, SensorFrame(0.0, {}, None, None, None), {}))
    assert pd.gait is not None
    assert out.desired_rad["ankle"] == pytest.approx(pd.gait.curve(Domain.NON_STANCE, "ankle").value(0.3))
    assert pd.swing_hold_rad == -math.inf
