"""The knee ID-CLF-QP's ``position_barrier`` option: knee_ankle_id_clf_qp's soft-range barrier
rows on the knee's qdd (docs/decisions/control.md, "Soft-range barrier on the knee QP"): the
same gains, the rows' bounds, the plan within them in the closed loop, and with the option off
the same bits as before."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from framework.config.device import DeviceSpec
from framework.config.loader import load_config, load_data_file
from framework.config.models import SafetyConfig
from framework.config.subject import SubjectSpec
from framework.controller import ControlInputs, ControllerContext
from framework.limits import joint_limits
from framework.loop import ControlLoop
from framework.model import KNEE_INDEX, NQ
from framework.signals import Domain, EstimatedState, SensorFrame
from plugins.id_clf_qp import N_VAR, SLACK, IdClfQp, IdClfQpForceEstimate, IdClfQpNoSensor
from plugins.knee_ankle_id_clf_qp import KneeAnkleIdClfQp, KneeAnkleIdClfQpConfig
from plugins.qp_backends import INF

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
GAIT = str(CONFIGS / "gaits" / "normative.yaml")
RATE_HZ = 166.0
VARIANTS = (IdClfQp, IdClfQpNoSensor, IdClfQpForceEstimate)


def context(device: DeviceSpec, safety: SafetyConfig | None = None, limits: bool = True,
            slot: str = "knee") -> ControllerContext:
    subject = load_data_file("subjects", "subject1", SubjectSpec, CONFIGS)
    lim = joint_limits(safety or SafetyConfig(), device, ("knee", "ankle"), RATE_HZ) if limits else {}
    return ControllerContext(slot, RATE_HZ, device, subject, GAIT, limits=lim)


def make(cls: type[IdClfQp], device: DeviceSpec, limits: bool = True, safety: SafetyConfig | None = None,
         **params: object) -> IdClfQp:
    ctrl = cls.from_params(dict(params), "knee")
    assert isinstance(ctrl, IdClfQp)
    ctrl.configure(context(device, safety, limits=limits))
    return ctrl


def state(rng: np.random.Generator, stance: bool) -> EstimatedState:
    q = np.array([0.3, 0.9, rng.uniform(-0.3, 0.2), rng.uniform(-0.02, 0.4), rng.uniform(-0.2, 0.2)])
    qd = np.array([1.0, rng.uniform(-0.3, 0.3), rng.uniform(-1, 1), rng.uniform(-5, 5), rng.uniform(-3, 3)])
    return EstimatedState(0.0, q, qd, Domain.STANCE if stance else Domain.NON_STANCE, float(rng.uniform(0.05, 0.95)),
                          np.array([5.0, -300.0, 2.0]), np.array([0.0, 500.0, 10.0]), True)


def tick(ctrl: IdClfQp, s: EstimatedState, applied: float | None = None) -> bool:
    inputs = ControlInputs(s.t_s, 1 / RATE_HZ, s, SensorFrame(s.t_s, {}, None, None, None), {"ankle": 5.0},
                           {} if applied is None else {"knee": applied})
    return ctrl.update(inputs).ok


# ------------------------------------------------------------------ the barrier itself

def test_the_knee_barrier_is_knee_ankles(device: DeviceSpec) -> None:
    """One derivation: the knee QP's barrier has the knee-and-ankle QP's range and gains bit for
    bit (the same limits, model, gait and order), for every variant and both orders."""
    for order in (2, 3):
        ka = KneeAnkleIdClfQp(KneeAnkleIdClfQpConfig(barrier_order=order), "ankle")
        ka.configure(context(device, slot="ankle"))
        assert ka.barriers is not None
        ref = ka.barriers[0]
        for cls in VARIANTS:
            ctrl = make(cls, device, position_barrier=True, barrier_order=order)
            b = ctrl.barrier
            assert b is not None
            assert (b.q_min, b.q_max, b.order, b.dt_s) == (ref.q_min, ref.q_max, ref.order, ref.dt_s)
            assert (b.omega, b.k0, b.k1, b.k2) == (ref.omega, ref.k0, ref.k1, ref.k2)
    # the decision record's number for the knee at order 3 (knee-ankle.md): 16.3 rad/s
    assert round(make(IdClfQp, device, position_barrier=True).barrier.omega, 1) == 16.3  # type: ignore[union-attr]


def test_off_by_default_and_off_without_limits(device: DeviceSpec) -> None:
    """Off by default (the compiled tick as before); asked for without the safety layer's limits
    in the context it is off, as knee_ankle_id_clf_qp's (stated in the option's description)."""
    off = make(IdClfQp, device)
    assert off.barrier is None and off._fused_output
    no_limits = make(IdClfQp, device, limits=False, position_barrier=True)
    assert no_limits.barrier is None and no_limits._fused_output
    assert tick(no_limits, state(np.random.default_rng(0), True))
    assert no_limits.barrier_ticks == 0
    on = make(IdClfQp, device, position_barrier=True)
    assert on.barrier is not None and not on._fused and not on._fused_output  # the numpy path


def test_rows_are_the_barriers_bounds(device: DeviceSpec) -> None:
    """At drawn states in both domains (last tick's planned knee qdd as the order-3 row's
    previous acceleration), the two rows are exactly JointBarrier.qdd_bounds, the rest of the
    problem is the paper's, and the plan meets the rows up to its slack."""
    rng = np.random.default_rng(7)
    for cls in VARIANTS:
        ctrl = make(cls, device, position_barrier=True)
        barrier = ctrl.barrier
        assert barrier is not None
        for i in range(30):
            s = state(rng, stance=bool(i % 2))
            ctrl.x_prev[KNEE_INDEX] = qdd_prev = float(rng.uniform(-60.0, 60.0))
            assert tick(ctrl, s, applied=float(rng.uniform(-30.0, 30.0)))
            low, high = barrier.qdd_bounds(float(s.q[KNEE_INDEX]), float(s.qd[KNEE_INDEX]), qdd_prev)
            buf = ctrl._bbuf
            assert (buf.b_in[1], buf.b_in[2]) == (high, -low)
            row_up, row_down = np.zeros(N_VAR + 1), np.zeros(N_VAR + 1)
            row_up[KNEE_INDEX], row_up[SLACK] = 1.0, -1.0
            row_down[KNEE_INDEX], row_down[SLACK] = -1.0, -1.0
            np.testing.assert_array_equal(buf.a_in[1], row_up)
            np.testing.assert_array_equal(buf.a_in[2], row_down)
            # the paper's problem inside, unchanged
            np.testing.assert_array_equal(buf.a_in[0, :N_VAR], ctrl._a_in[0])
            np.testing.assert_array_equal(buf.a_eq[:, :N_VAR], ctrl._a_eq)
            np.testing.assert_array_equal(buf.lb[:N_VAR], ctrl._lb)
            assert (buf.lb[SLACK], buf.ub[SLACK]) == (0.0, INF)
            assert ctrl.last_barrier is not None and ctrl.last_x is not None
            slack = ctrl.last_barrier[2]
            qdd = float(ctrl.last_x[KNEE_INDEX])
            assert low - slack - 1e-6 <= qdd <= high + slack + 1e-6
        assert ctrl.barrier_ticks == 30


def test_a_knee_driven_toward_its_minimum_is_held_at_the_lower_row(device: DeviceSpec) -> None:
    """A 0.25 rad guard margin (the knee's soft minimum 0.20 rad, above the gait's terminal swing
    0.07): the knee at rest 0.02 rad above it at swing tau 0.8 (desired 0.24 rad falling at
    2.5 rad/s per unit tau). The QP without the rows plans the knee's qdd toward the minimum
    (-38.7 rad/s^2 measured); with them the lower row binds and the plan is its bound (-0.40)."""
    safety = SafetyConfig(joint_limit_margin_rad=0.25)
    lim = joint_limits(safety, device, ("knee",), RATE_HZ)["knee"]
    q = np.array([0.3, 0.9, -0.2, lim.position_min_rad + 0.02, 0.0])
    qd = np.array([0.8, 0.0, 0.0, 0.0, 0.0])
    s = EstimatedState(0.0, q, qd, Domain.NON_STANCE, 0.8, np.array([0.0, -60.0, 0.0]),
                       np.array([math.nan, 0.0, 0.0]), False)
    on = make(IdClfQp, device, safety=safety, position_barrier=True)
    off = make(IdClfQp, device, safety=safety)
    assert tick(on, s) and tick(off, s)
    assert on.barrier is not None and on.last_barrier is not None and on.last_x is not None
    assert off.last_x is not None
    low, high = on.barrier.qdd_bounds(float(q[KNEE_INDEX]), 0.0, 0.0)
    active, relaxed, slack = on.last_barrier
    assert active and not relaxed and on.barrier_active == 1 and on.barrier_relaxed == 0
    assert float(off.last_x[KNEE_INDEX]) < 20.0 * low < 0.0  # off: toward the limit, 20x the row's bound
    assert float(on.last_x[KNEE_INDEX]) == pytest.approx(low - slack, abs=1e-6)
    assert slack <= on._relax_tol < high - low


def test_option_off_gives_the_same_bits(device: DeviceSpec) -> None:
    """position_barrier false (given explicitly) and its other parameters changed: the same
    outputs bit for bit as the default, on the compiled and the numpy path."""
    rng = np.random.default_rng(3)
    states = [state(rng, stance=bool(i % 3)) for i in range(40)]
    for kernel in (True, False):
        ref = make(IdClfQp, device, kernel=kernel)
        other = make(IdClfQp, device, kernel=kernel, position_barrier=False, barrier_order=2, w_barrier_slack=10.0)
        applied = None
        for s in states:
            a, b = (c.update(ControlInputs(s.t_s, 1 / RATE_HZ, s, SensorFrame(s.t_s, {}, None, None, None),
                                           {"ankle": 5.0}, {} if applied is None else {"knee": applied}))
                    for c in (ref, other))
            assert a.torque_nm["knee"] == b.torque_nm["knee"] or (math.isnan(a.torque_nm["knee"])
                                                                 and math.isnan(b.torque_nm["knee"]))
            assert ref.last_x is not None and other.last_x is not None
            np.testing.assert_array_equal(ref.last_x, other.last_x)
            applied = a.torque_nm["knee"] if a.ok else None


# ------------------------------------------------------------------ closed loop, lockstep

def _walk(barrier: bool, seconds: float = 5.0) -> tuple[float, float, int, list[bool]]:
    """The real loop in lockstep on the rubber floor with a 0.25 rad guard margin (the knee's soft
    minimum 0.20 rad, above the normative gait's stance and terminal-swing knee): (the soft
    minimum, the lowest measured knee, ticks below it, per barrier tick whether the plan met
    the rows up to the slack)."""
    config = load_config(CONFIGS / "sim_rubber_floor.yaml", [
        "safety.joint_limit_margin_rad=0.25", "scheduler.realtime=false", "dashboard.enabled=false",
        "recording.enabled=false", f"controllers.knee.params.position_barrier={str(barrier).lower()}"])
    loop = ControlLoop.from_config(config, telemetry=False)
    ctrl = loop.manager.slots["knee"].active
    assert isinstance(ctrl, IdClfQp) and ctrl.limits is not None
    q_min = ctrl.limits.position_min_rad
    knee, within = [], []
    loop.services.start()
    loop.hal.start()
    try:
        for i in range(int(seconds / loop.dt)):
            before = ctrl.barrier_ticks
            assert loop.tick(i, i * loop.dt, 0.0)
            knee.append(float(loop.rec["joint_pos_rad"][0]))
            if ctrl.barrier is not None and ctrl.barrier_ticks > before:  # a tick the QP solved with the rows
                assert ctrl.last_x is not None and ctrl.last_barrier is not None
                low, high = -float(ctrl._bbuf.b_in[2]), float(ctrl._bbuf.b_in[1])
                qdd, slack = float(ctrl.last_x[KNEE_INDEX]), ctrl.last_barrier[2]
                within.append(low - slack - 1e-6 <= qdd <= high + slack + 1e-6)
    finally:
        loop.hal.stop()
        loop.services.stop()
    return q_min, min(knee), sum(k < q_min for k in knee), within


def test_in_the_loop_the_knee_stays_inside_its_soft_range_only_with_the_barrier() -> None:
    """Tracking alone drives the knee through a soft minimum that cuts into the gait (measured:
    -0.06 rad against 0.20, 88 ticks below in 5 s); with the barrier the same run plans every
    tick within the rows and the measured knee never goes below it."""
    q_min, lowest_off, below_off, within_off = _walk(False)
    assert q_min == pytest.approx(0.20)
    assert lowest_off < q_min - 0.1 and below_off >= 20 and within_off == []  # the premise
    _, lowest_on, below_on, within_on = _walk(True)
    assert len(within_on) >= 0.95 * int(5.0 * RATE_HZ) and all(within_on)
    assert below_on == 0 and lowest_on >= q_min


def test_inertia_at_zero_is_the_models(device: DeviceSpec) -> None:
    """The gain's inertia is the model's D at q = 0 with armature: a larger one, a slower barrier."""
    from framework.model import DeviceModel

    with_arm, without = (make(IdClfQp, device, position_barrier=True, include_armature=a) for a in (True, False))
    assert with_arm.barrier is not None and without.barrier is not None
    m = DeviceModel(device, include_armature=True)
    m.compute(np.zeros(NQ), np.zeros(NQ))
    m0 = DeviceModel(device, include_armature=False)
    m0.compute(np.zeros(NQ), np.zeros(NQ))
    assert with_arm.barrier.omega / without.barrier.omega == pytest.approx(
        math.sqrt(m0.D[KNEE_INDEX, KNEE_INDEX] / m.D[KNEE_INDEX, KNEE_INDEX]), rel=1e-12)
