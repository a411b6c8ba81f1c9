"""``knee_ankle_id_clf_qp``: the force-sensing ID-CLF-QP on knee and ankle with the
multi-contact domains of a heel-toe roll (the paper's future work, issue 15 item 2).

One controller claims both joints. Outputs y = (q_knee - y_d,knee(tau), q_ankle -
y_d,ankle(tau)); the RES-CLF is the two-output CARE CLF with epsilon (``framework.clf``).
The model is completed by measurements as in ``id_clf_qp``: the load cell's socket wrench
F_f and the insole's vertical force F_z; the horizontal ground force is held by the no-slip
rows of the active contact. The insole's pitch moment is not imposed: the ground moment is
the contact's (none about a point contact, a CoP within the sole in flat foot), because the
ankle torque produces it through a light foot (docs/decisions/knee-ankle.md).

Stance is split by :class:`HeelToeGuard` into heel strike (heel point contact), flat
foot (heel and toe: the sole as a line contact, two point constraints) and toe roll (toe
point contact); non-stance has no contact. The guard is the hybrid system's: the forefoot
loading ends heel strike, the heel unloading ends flat foot, forward only within a stance,
on the insole's heel and forefoot region loads with hysteresis and a minimum dwell; the
estimator's own load guard decides stance and non-stance. The active contact points' planar Jacobians (``heel`` / ``toe``
frames of :mod:`framework.model`) give the soft contact rows and carry the ground wrench.

Decision variables x = (qdd[5], u_knee, u_ankle, lambda = (f_x, f_z, m_y) at the contact
point, delta, s_knee, s_ankle). Cost: w_out |J_y qdd + b_y - nu_pd|^2 + sum over contact rows
w |J_c qdd + Jdot_c qd|^2 + rho delta^2 + w_b |s|^2 + sigma |x - x_prev|^2; subject to
D qdd + H = B u + J_p^T lambda + J_f^T F_f, f_z = F_z measured, m_y by the domain, the CLF
row relaxed by delta >= 0, the two torque boxes, and per joint two exponential control
barrier rows on its soft range (hdd + k1 hd + k0 h >= 0 for h = q - q_min and q_max - q,
relaxed by s_j >= 0; :class:`JointBarrier`; by default third order, the slew window
moving the acceleration). Weights and their reasons are
``id_clf_qp``'s (:class:`plugins.id_clf_qp.IdClfQpConfig`, ``docs/decisions/control.md``).
"""

from __future__ import annotations

import enum
import math
import time
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from framework.clf import ResClf
from framework.config.base import StrictModel, bounded
from framework.controller import ControlInputs, Controller, ControllerContext
from framework.gait import Gait, StancePhase, SwitchBlend, load_gait, resolve_gait_path
from framework.insole import insole_layout
from framework.limits import JointLimits
from framework.model import ANKLE_INDEX, KNEE_INDEX, NQ, DeviceModel, JointFriction
from framework.signals import ControllerOutput, Domain, EstimatedState, FloatArray, QpStatus
from plugins._barrier import JointBarrier, gait_top_speed, soft_range_barrier
from plugins.id_clf_qp import IdClfQpConfig
from plugins.qp_backends import INF, QpBuffers, QpResult, make_backend

N_OUT = 2
U = slice(NQ, NQ + 2)
LAM = slice(NQ + 2, NQ + 5)  # ground wrench (fx, fz, my) at the active contact point, world axes
DELTA = NQ + 5
SLACK = slice(NQ + 6, NQ + 8)  # barrier slack per joint (knee, ankle)
N_VAR = NQ + 8
#: inequality rows: the CLF, then per joint (knee, ankle) its upper and lower barrier row
N_IN = 5
BARRIER_ROWS = slice(1, 5)
JOINTS = ("knee", "ankle")
_IDX = (KNEE_INDEX, ANKLE_INDEX)


class ContactDomain(enum.IntEnum):
    """Sub-domain of the heel-toe roll; the value is what the tick record stores."""

    NON_STANCE = 0
    HEEL = 1   # heel strike: heel point contact
    FLAT = 2   # flat foot: heel and toe in contact (line contact)
    TOE = 3    # toe roll: toe point contact


#: Contact points (model frame names) of each sub-domain.
CONTACT_FRAMES: dict[ContactDomain, tuple[str, ...]] = {
    ContactDomain.NON_STANCE: (),
    ContactDomain.HEEL: ("heel",),
    ContactDomain.FLAT: ("heel", "toe"),
    ContactDomain.TOE: ("toe",),
}
#: Where the ground wrench decision variable acts: the contact point, or for the line
#: contact the sole point under the ankle (the insole's moment reference).
CONTACT_POINT: dict[ContactDomain, str] = {
    ContactDomain.HEEL: "heel", ContactDomain.FLAT: "sole", ContactDomain.TOE: "toe"}


class HeelToeGuard:
    """Hybrid-domain detector of the heel-toe roll from the insole's region loads.

    The domains and guards of multi-contact walking (Zhao, Ames et al., multi-contact
    AMPRO gaits): heel strike -> flat foot when the forefoot loads (toe strike), flat foot
    -> toe roll when the heel unloads (heel lift), lift-off when the foot unloads. Within one
    stance the sequence only moves forward, so each sub-domain appears at most once and none
    is re-entered; it starts again at the next foot strike. Stance itself (foot strike and
    lift-off) is the estimator's load guard, so both QPs of the fallback pair agree on it.

    A region is loaded above ``on_n`` and unloaded below ``off_n`` (hysteresis: between the
    two it keeps its last state). A switch also needs ``min_dwell_s`` in the current
    sub-domain, and a heel lift ``min_flat_s`` of flat foot. At foot strike the sub-domain is
    where the load is: heel only -> heel strike, forefoot only -> toe roll (a toe-first
    touch-down), both or neither (the load on the midfoot) -> flat foot. A heel that
    unloads before the forefoot loads has rolled onto the midfoot: flat foot too. Toe roll
    needs the forefoot loaded and the heel unloaded.
    """

    def __init__(self, on_n: float, off_n: float, min_dwell_s: float, min_flat_s: float = 0.0) -> None:
        if not 0.0 <= off_n < on_n:
            raise ValueError(f"region unload threshold ({off_n} N) must be >= 0 and below the "
                             f"load threshold ({on_n} N)")
        if min_dwell_s < 0.0 or min_flat_s < 0.0:
            raise ValueError("dwell times must be >= 0")
        self.on_n = on_n
        self.off_n = off_n
        self.min_dwell_s = min_dwell_s
        self.min_flat_s = min_flat_s
        self.reset()

    def reset(self) -> None:
        self.domain = ContactDomain.NON_STANCE
        self.t_switch_s = -math.inf
        self.switches = 0
        self.heel_loaded = self.fore_loaded = False

    def _regions(self, heel_n: float, fore_n: float) -> None:
        # hysteresis per region; a NaN load keeps the region's state
        if self.heel_loaded:
            self.heel_loaded = not heel_n < self.off_n
        else:
            self.heel_loaded = heel_n > self.on_n
        if self.fore_loaded:
            self.fore_loaded = not fore_n < self.off_n
        else:
            self.fore_loaded = fore_n > self.on_n

    def update(self, stance: bool, heel_n: float, fore_n: float, t_s: float,
               heel_rise: bool = False) -> ContactDomain:
        """One sample: the estimator's stance flag and the heel / forefoot region loads [N].
        ``heel_rise``: the controller plans a heel rise (its ankle at the dorsiflexion barrier),
        so flat foot may go to toe roll with the forefoot loaded though the heel still is."""
        d = self.domain
        if not stance:
            self.heel_loaded = self.fore_loaded = False
            new = ContactDomain.NON_STANCE
        else:
            self._regions(heel_n, fore_n)
            heel, fore = self.heel_loaded, self.fore_loaded
            held = t_s - self.t_switch_s
            new = d
            if d == ContactDomain.NON_STANCE:
                new = (ContactDomain.HEEL if heel and not fore else
                       ContactDomain.TOE if fore and not heel else ContactDomain.FLAT)
            elif held < self.min_dwell_s:
                pass
            elif d == ContactDomain.HEEL and (fore or not heel):
                new = ContactDomain.FLAT
            elif d == ContactDomain.FLAT and fore and (heel_rise or not heel) and held >= self.min_flat_s:
                new = ContactDomain.TOE
        if new != d:
            self.domain = new
            self.t_switch_s = t_s
            self.switches += 1
        return new


def daqp_without_reduction(buf: QpBuffers, h: FloatArray, f: FloatArray) -> tuple[FloatArray | None, int]:
    """The problem in ``buf`` solved by daqp without its equality reduction: (x or None,
    iterations). ``plugins.qp_backends`` forces the reduction (without it daqp misreports some
    saturated swing problems); with it daqp misreports some stance-end problems of this QP
    as infeasible that are feasible (qdd and delta are free; docs/decisions/knee-ankle.md)."""
    import daqp

    n, n_in = buf.lb.size, buf.b_in.size
    a = np.vstack([buf.a_eq, buf.a_in])
    bu = np.concatenate([buf.ub, buf.b_eq, buf.b_in])
    bl = np.concatenate([buf.lb, buf.b_eq, np.full(n_in, -INF)])
    sense = np.zeros(bu.size, dtype=np.intc)
    sense[n:n + buf.b_eq.size] = 5  # equality rows
    sense[:n][buf.lb == buf.ub] = 5  # fixed variables
    x, _, flag, info = daqp.solve(h, f, a, bu, bl, sense, eq_reduction=0)
    iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
    return (np.asarray(x) if flag in (1, 2) else None), iters


class KneeAnkleIdClfQpConfig(IdClfQpConfig):
    """``id_clf_qp``'s parameters (same meaning, same defaults) plus the heel-toe guard.

    Regions, as fractions of the insole from its heel edge (0) to its toe (1): the heel
    region ends at 30 % (the insole outline's heel section, framework/insole.py), the
    forefoot region starts at 70 % (the ball section, the metatarsal heads, and the toes).
    Thresholds, written down before the first run from the SP049 noise model
    (REFERENCE_DATA section 4: white noise 0.5 % of 206.8 kPa per cell, clipped at zero):
    an unloaded cell reads 0.07 +- 0.10 N, so an unloaded region of 28-38 cells reads
    2-3 N +- 0.6 N. Unloaded below 10 N (more than 10 sd above that floor, so a lifted heel
    reads unloaded and noise never reads as load); loaded above 20 N (a 10 N band, over 15
    region sd, so noise cannot chatter; 20 N is under 3 % of the subject's weight, far
    below a stance region's hundreds of N). The gain (5 %) and play (5 % of peak) errors
    scale with the load and close at zero, so they do not move these low thresholds.
    Dwell: 30 ms, twice the insole's averaging window (3 scans at 200 Hz). Heel lift not
    within 0.1 s of foot flat: foot flat at about 12 % and heel-off at about 31 % of the
    stride (Perry and Burnfield, Gait Analysis), 0.2 s at a 1.1 s stride; 0.1 s is half of
    that, so the forefoot's landing bounce (the heel unloading for 30-50 ms as the
    forefoot lands) is not taken for a heel lift.
    """

    heel_region_fraction: float = bounded(0.30, ge=0.0, le=1.0,
                                          description="heel region: insole cells behind this fraction")
    forefoot_region_fraction: float = bounded(0.70, ge=0.0, le=1.0,
                                              description="forefoot region: insole cells ahead of this fraction")
    region_on_n: float = bounded(20.0, ge=0.0, le=1000.0, description="a region is loaded above this force")
    region_off_n: float = bounded(10.0, ge=0.0, le=1000.0, description="a region is unloaded below this force")
    min_contact_dwell_s: float = bounded(0.03, ge=0.0, le=0.5, description="minimum time in a sub-domain")
    min_flat_s: float = bounded(0.1, ge=0.0, le=0.5, description="shortest flat foot before a toe roll")
    position_barrier: bool = Field(True, description=(
        "plan within the soft joint range: an exponential control barrier row per bound on the QP's qdd "
        "(needs the safety layer's limits in the controller context)"))
    w_barrier_slack: float = bounded(1e6, ge=1.0, le=1e9, description=(
        "weight on each joint's barrier slack^2 (four orders above w_contact: relaxed only where the "
        "torque box leaves no qdd that keeps the barrier)"))
    barrier_order: Literal[2, 3] = Field(3, description=(
        "3 (adopted by the criterion written before its runs): with the jerk over one tick from last "
        "tick's qdd, the slew window moving the acceleration; 2: hdd + k1 hd + k0 h >= 0 (measured, "
        "not adopted)"))
    barrier_heel_rise: bool = Field(False, description=(
        "contact-aware dorsiflexion barrier: flat foot -> toe roll also while the heel is loaded when "
        "the ankle's upper barrier row bound on the last tick (the planned heel rise gets the toe "
        "contact model); measured, not adopted: docs/decisions/knee-ankle.md, fourth session"))

    @model_validator(mode="after")
    def _ordered(self) -> KneeAnkleIdClfQpConfig:
        if self.clf_mode != "constraint":
            raise ValueError("knee_ankle_id_clf_qp supports clf_mode 'constraint' only")
        if "switch_blend_accel" in self.model_fields_set:  # inherited, not used: its blends keep y, y'
            raise ValueError("switch_blend_accel has no effect in knee_ankle_id_clf_qp (its switch "
                             "blends keep y and y' continuous only)")
        if self.heel_region_fraction >= self.forefoot_region_fraction:
            raise ValueError(f"heel_region_fraction ({self.heel_region_fraction}) must be below "
                             f"forefoot_region_fraction ({self.forefoot_region_fraction})")
        if self.region_off_n >= self.region_on_n:
            raise ValueError(f"region_off_n ({self.region_off_n} N) must be below region_on_n "
                             f"({self.region_on_n} N)")
        return self


class KneeAnkleIdClfQp(Controller[KneeAnkleIdClfQpConfig]):
    """Force-sensing ID-CLF-QP on knee and ankle with heel / flat / toe contact domains."""

    Config: ClassVar[type[StrictModel]] = KneeAnkleIdClfQpConfig
    needs: ClassVar[frozenset[str]] = frozenset({"joints", "load_cell", "insole", "imu"})
    takes_over_slots: ClassVar[bool] = True  # the other joint's slot stands by: half of the fallback pair

    def __init__(self, config: KneeAnkleIdClfQpConfig, slot: str) -> None:
        super().__init__(config, slot)
        p = config
        q = np.diag([p.q_diag[0]] * N_OUT + [p.q_diag[1]] * N_OUT)
        self.clf = ResClf.build(q, p.epsilon, p.gamma)
        kp, kd = self.clf.pd_gains()
        self.kp = np.diag(kp).copy() if p.kp is None else np.full(N_OUT, p.kp)
        self.kd = np.diag(kd).copy() if p.kd is None else np.full(N_OUT, p.kd)
        self.rate = self.clf.gamma / self.clf.eps
        self._pe = self.clf.p_eps
        self._lf_m = self.clf.f.T @ self._pe + self._pe @ self.clf.f
        self._lg_m = 2.0 * self._pe @ self.clf.g
        self.backend = make_backend(p.backend, N_VAR, NQ, N_IN, p.warm_start)
        # id_clf_qp's switch blend, one per output (off at the default switch_blend_s = 0)
        self._blends = (SwitchBlend(p.switch_blend_s), SwitchBlend(p.switch_blend_s))
        self.guard = HeelToeGuard(config.region_on_n, config.region_off_n, config.min_contact_dwell_s,
                                  config.min_flat_s)
        # insole cell weights (kPa -> N) of the heel and forefoot regions, set in configure
        self._heel_w = np.zeros(0)
        self._fore_w = np.zeros(0)
        self._heel_x, self._toe_x, self._sole_length = 0.0, 1.0, 1.0
        self.model: DeviceModel | None = None
        self.friction: JointFriction | None = None  # friction_model: device (set in configure)
        #: (knee, ankle) friction torque the last tick's model had in H (zeros without it)
        self.last_friction_nm = (0.0, 0.0)
        self.gait: Gait | None = None
        self.u_max = np.zeros(N_OUT)
        #: per joint (knee, ankle), the safety layer's limits (plan_within_limits) or None
        self._limits: tuple[JointLimits, JointLimits] | None = None
        #: ticks whose slew-windowed QP daqp could not solve (solved again on the full box)
        self.slew_retries = 0
        #: ticks daqp's forced equality reduction reported infeasible (solved again without it)
        self.numeric_retries = 0
        #: per joint (knee, ankle) the barrier on its soft range, or None (off, or no limits)
        self.barriers: tuple[JointBarrier, JointBarrier] | None = None
        #: ticks solved with the barrier rows, ticks a row was active (binding), ticks a slack
        #: was used (relaxed: it moves a joint by more than 1 micro-rad in one tick), per joint
        self.barrier_ticks = 0
        self.ankle_upper_bound = False
        self.barrier_active = np.zeros(N_OUT, dtype=np.int64)
        self.barrier_relaxed = np.zeros(N_OUT, dtype=np.int64)
        #: the last tick's (active, relaxed) per joint and slack [rad/s^2]
        self.last_barrier: tuple[tuple[bool, bool], tuple[bool, bool], FloatArray] | None = None
        self._relax_tol = 0.0
        self.x_prev = np.zeros(N_VAR)
        self.last_x: FloatArray | None = None
        self.last_domain = ContactDomain.NON_STANCE
        #: (J_y, b_y, nu, V, LfV, LgV) of the last tick, for checks against the model
        self.last_terms: tuple[FloatArray, FloatArray, FloatArray, float, float, FloatArray] | None = None

    def commanded_joints(self) -> tuple[str, ...]:
        return JOINTS

    def configure(self, context: ControllerContext) -> None:
        if context.gait_file is None:
            raise ValueError("knee_ankle_id_clf_qp needs a gait file (run config 'gait:')")
        self.gait = load_gait(resolve_gait_path(context.gait_file, context.base_dir or Path.cwd()))
        self.model = DeviceModel(context.device, include_armature=self.config.include_armature)
        # id_clf_qp's friction option: the controller's device file, not the plant's
        self.friction = (JointFriction.from_device(context.device, self.config.friction_velocity_window_s)
                         if self.config.friction_model == "device" else None)
        joints = context.device.joints
        scale = self.config.torque_limit_scale
        self.u_max = np.array([joints.knee.torque_limit_nm, joints.ankle.torque_limit_nm]) * scale
        limits = context.limits
        both = "knee" in limits and "ankle" in limits
        self._limits = (limits["knee"], limits["ankle"]) if self.config.plan_within_limits and both else None
        if self.config.position_barrier and both:
            self.barriers = tuple(  # type: ignore[assignment]
                soft_range_barrier(context.device, self.config.include_armature, limits[j], self.gait, j, idx,
                                   self.config.barrier_order, context.rate_hz)
                for j, idx in zip(JOINTS, _IDX, strict=True))
        else:
            self.barriers = None
        # relaxed: the slack moves the joint by more than 1e-6 rad over one tick (s dt^2 / 2)
        self._relax_tol = 2e-6 * context.rate_hz * context.rate_hz
        foot = context.device.foot
        sole = foot.toe_x_m - foot.heel_x_m
        self._heel_x, self._toe_x, self._sole_length = foot.heel_x_m, foot.toe_x_m, sole
        p = self.config
        geometry = foot.insole
        layout = insole_layout(geometry)
        frac = (layout.x_m - geometry.heel_x_m) / geometry.length_m
        to_n = layout.cell_area_m2 * 1e3  # kPa over one cell -> N
        self._heel_w = np.where(frac < p.heel_region_fraction, to_n, 0.0)
        self._fore_w = np.where(frac > p.forefoot_region_fraction, to_n, 0.0)
        for name, weights in (("heel_region_fraction", self._heel_w), ("forefoot_region_fraction", self._fore_w)):
            if not weights.any():  # a region without cells is never loaded: its domain never comes
                raise ValueError(f"{name} ({getattr(p, name)}) leaves no insole cell in its region "
                                 f"({layout.n_cells} cells from the heel edge at 0 to the toe at 1)")
        ph = self.gait.phase
        # The stance phase is framework.gait's (forward hip position, or socket x for old
        # gait files): one definition for the estimator and every controller.
        self._phase_fn = StancePhase(ph)
        self._span = float(ph.span_m)
        self._non_stance_s = ph.non_stance_duration_s
        self._curves = {d: tuple(self.gait.curve(d, j) for j in JOINTS) for d in (Domain.STANCE, Domain.NON_STANCE)}

    def activate(self, state: EstimatedState) -> None:
        self.x_prev[:] = 0.0
        self.guard.reset()
        self.last_domain = ContactDomain.NON_STANCE
        for blend in self._blends:
            blend.reset()

    # ------------------------------------------------------------------ pieces

    def _fail(self, status: QpStatus, reason: str, solve_time_s: float = 0.0) -> ControllerOutput:
        return ControllerOutput(dict.fromkeys(JOINTS, math.nan), qp_status=status, solve_time_s=solve_time_s,
                                ok=False, reason=reason, contact_domain=int(self.last_domain))

    def outputs(self, state: EstimatedState, model: DeviceModel) -> tuple[FloatArray, FloatArray, FloatArray,
                                                                           FloatArray, FloatArray, FloatArray]:
        """(y, ydot, y_d, ydot_d, J_y (2x5), b_y) of the two outputs; ydd = J_y qdd + b_y.

        The stance phase's dependence on q is framework.gait's phase coordinate over the
        sole point: d tau / dq = (J_f,x - J_sole,x + hip lever on the pitch) / span.
        """
        stance = state.domain == Domain.STANCE
        tau = state.phase
        grad = np.zeros(NQ)
        drift = 0.0
        if stance and 0.0 < tau < 1.0:
            grad = model.J_f[0] - model.J_h[0]  # span * d tau / d q of the socket over the sole
            # the hip's lever on the socket pitch (zero for a socket_x phase)
            dx_dpitch, pitch_drift = self._phase_fn.pitch_terms(float(state.q[2]), float(state.qd[2]))
            grad[2] += dx_dpitch
            grad /= self._span
            taud = float(grad @ state.qd)
            drift = (pitch_drift - float(model.Jdot_h_qd[0])) / self._span
        else:
            # non-stance: time phase over the estimator's (possibly adapted) duration, from the
            # lift-off tick until it is clipped at 1
            taud = 0.0
            if not stance and tau < 1.0:
                expected = state.non_stance_duration_s
                taud = 1.0 / (expected if expected > 0.0 else self._non_stance_s)
        curves = self._curves[Domain.STANCE if stance else Domain.NON_STANCE]
        y, ydot, yd, ydd_d, by = (np.zeros(N_OUT) for _ in range(5))
        jy = np.zeros((N_OUT, NQ))
        for i, (curve, idx) in enumerate(zip(curves, _IDX, strict=True)):
            d0, d1, d2 = curve.evaluate(tau)
            yd[i], ydd_d[i] = d0, d1 * taud
            y[i] = float(state.q[idx]) - d0
            ydot[i] = float(state.qd[idx]) - d1 * taud
            jy[i, idx] = 1.0
            if self.config.phase_in_jacobian:
                jy[i] -= d1 * grad
                by[i] = -d2 * taud * taud - d1 * drift
            else:
                by[i] = -d2 * taud * taud
        if self.config.switch_blend_s > 0.0:
            # continuous through a domain switch or a phase clip: regulate y - c, feed c'' forward
            for i, blend in enumerate(self._blends):
                c, cd, cdd = blend.correction(state.domain, state.phase, state.t_s, float(y[i]), float(ydot[i]))
                y[i] -= c
                ydot[i] -= cd
                by[i] -= cdd
        return y, ydot, yd, ydd_d, jy, by

    def contact_rows(self, domain: ContactDomain, model: DeviceModel) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(J_c, Jdot_c qd, sqrt(2 w)) of the active contact's soft rows.

        A point contact (heel, toe) holds the point: its x row (unmeasured force, w_contact)
        and z row (measured F_z, w_contact_measured). The line contact (flat foot) holds heel
        and toe; its two points' z rows are split into their mean (the measured F_z
        direction, w_contact_measured) and their difference over the sole length (the foot's
        pitch, whose moment is not taken from the insole: w_contact).
        """
        p = self.config
        wc, wm = math.sqrt(2.0 * p.w_contact), math.sqrt(2.0 * p.w_contact_measured)
        if domain == ContactDomain.NON_STANCE:
            return np.zeros((0, NQ)), np.zeros(0), np.zeros(0)
        if domain != ContactDomain.FLAT:
            frame = "heel" if domain == ContactDomain.HEEL else "toe"
            return model.frame_jacobian(frame)[0:2], model.frame_jdot_qd(frame)[0:2], np.array([wc, wm])
        jh, jt = model.frame_jacobian("heel"), model.frame_jacobian("toe")
        dh, dt = model.frame_jdot_qd("heel"), model.frame_jdot_qd("toe")
        length = self._sole_length
        jc = np.vstack([jh[0], 0.5 * (jh[1] + jt[1]), (jt[1] - jh[1]) / length])
        jdc = np.array([dh[0], 0.5 * (dh[1] + dt[1]), (dt[1] - dh[1]) / length])
        return jc, jdc, np.array([wc, wm, wc])

    def clf_terms(self, y: FloatArray, ydot: FloatArray) -> tuple[float, float, FloatArray]:
        xi = np.concatenate([y, ydot])
        return float(xi @ self._pe @ xi), float(xi @ self._lf_m @ xi), np.asarray(xi @ self._lg_m)

    def _slew_window(self, inputs: ControlInputs, lb: FloatArray, ub: FloatArray) -> bool:
        """Narrow the torque boxes to what the safety layer passes this tick (the peak and the
        slew from the torques written last tick); False if none was written yet."""
        limits = self._limits
        assert limits is not None
        done = False
        for i, name in enumerate(JOINTS):
            applied = inputs.applied_nm.get(name)
            if applied is None:
                continue
            u = NQ + i
            lb[u], ub[u] = limits[i].torque_window(applied, float(self.u_max[i]))
            done = True
        return done

    def _barrier_rows(self, state: EstimatedState, a_in: FloatArray, b_in: FloatArray,
                      lb: FloatArray, ub: FloatArray) -> None:
        """Write the barrier rows (or, without barriers, rows that never bind and fixed zero slacks)."""
        rows = a_in[BARRIER_ROWS]
        rows[:] = 0.0
        barriers = self.barriers
        if barriers is None:
            b_in[BARRIER_ROWS] = INF
            lb[SLACK] = ub[SLACK] = 0.0
            return
        lb[SLACK], ub[SLACK] = 0.0, INF
        for j, (barrier, idx) in enumerate(zip(barriers, _IDX, strict=True)):
            low, high = barrier.qdd_bounds(float(state.q[idx]), float(state.qd[idx]), float(self.x_prev[idx]))
            up, down = 2 * j, 2 * j + 1
            rows[up, idx], rows[up, SLACK.start + j] = 1.0, -1.0  # qdd - s <= high
            rows[down, idx], rows[down, SLACK.start + j] = -1.0, -1.0  # -qdd - s <= -low
            b_in[1 + up], b_in[1 + down] = high, -low

    def _count_barrier(self, x: FloatArray, a_in: FloatArray, b_in: FloatArray) -> None:
        gap = b_in[BARRIER_ROWS] - a_in[BARRIER_ROWS] @ x
        slack = x[SLACK].copy()
        active = (bool(min(gap[0], gap[1]) <= 1e-6), bool(min(gap[2], gap[3]) <= 1e-6))
        relaxed = (bool(slack[0] > self._relax_tol), bool(slack[1] > self._relax_tol))
        # the ankle's upper (dorsiflexion) row bound: the contact-aware variant's heel rise
        self.ankle_upper_bound = bool(gap[2] <= 1e-6)
        self.barrier_ticks += 1
        self.barrier_active += active
        self.barrier_relaxed += relaxed
        self.last_barrier = (active, relaxed, slack)

    def _solve(self, h: FloatArray, f: FloatArray) -> QpResult:
        """The backend's solve; for native daqp, a problem its forced equality reduction reports
        infeasible is solved again without the reduction (:func:`daqp_without_reduction`)."""
        res = self.backend.solve_buffers(h, f, self.x_prev)
        if res.x is not None or res.status != QpStatus.INFEASIBLE or self.backend.name != "daqp_native":
            return res
        self.numeric_retries += 1
        buf = self.backend.buffers
        assert buf is not None
        t0 = time.perf_counter()
        x, iters = daqp_without_reduction(buf, h, f)
        dt = res.solve_time_s + time.perf_counter() - t0
        return QpResult(x, res.status if x is None else QpStatus.SOLVED, res.iterations + iters, dt)

    # ------------------------------------------------------------------ tick

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        model = self.model
        if model is None or self.gait is None:
            return self._fail(QpStatus.FAILED, "not configured")
        state = inputs.state
        if not state.valid:
            # the stance/swing sequence is unknown while the state is: the next stance starts
            # afresh at its touch-down (never in the sub-domain of a stance before the gap)
            self.guard.reset()
            self.last_domain = ContactDomain.NON_STANCE
            return self._fail(QpStatus.NOT_APPLICABLE, f"state invalid: {state.reason}")
        ff = state.socket_wrench
        _, fz, my = (float(v) for v in state.ground)
        stance = state.domain == Domain.STANCE
        insole = inputs.sensors.insole
        cells = insole.cells_kpa if insole is not None else None
        # the guard follows every tick's stance flag, even those this controller cannot serve
        # (a NaN load holds a region's state), so a lift-off is never missed
        cells_ok = cells is not None and cells.shape == self._heel_w.shape
        heel_n = fore_n = math.nan
        if cells is not None and cells_ok:
            heel_n, fore_n = float(cells @ self._heel_w), float(cells @ self._fore_w)
        rise = self.config.barrier_heel_rise and self.ankle_upper_bound
        self.ankle_upper_bound = False  # last tick's only: a failed tick leaves it clear
        domain = self.guard.update(stance, heel_n, fore_n, state.t_s, heel_rise=rise)
        self.last_domain = domain
        if not (np.all(np.isfinite(ff)) and math.isfinite(fz) and math.isfinite(my)):
            return self._fail(QpStatus.NOT_APPLICABLE, "measured forces missing")
        if not cells_ok:
            got = "no insole frame" if cells is None else f"{cells.size} cells"
            return self._fail(QpStatus.NOT_APPLICABLE, f"insole cell map missing ({got}, the heel-toe guard "
                              f"needs {self._heel_w.size}): the region loads decide the contact domain")
        model.compute(state.q, state.qd)
        if self.friction is not None:
            # both torques are decision variables: the load losses at the torques written last
            # tick (id_clf_qp's _add_friction: the slew window bounds the change), H stays linear
            written = [inputs.applied_nm.get(name, math.nan) for name in JOINTS]
            uk, ua = (v if math.isfinite(v) else float(self.x_prev[NQ + i]) for i, v in enumerate(written))
            self.last_friction_nm = self.friction.add_to(model.H, state.qd, uk, ua)
        y, ydot, yd, yd_dot, jy, by = self.outputs(state, model)
        nu = -self.kp * y - self.kd * ydot
        p = self.config
        v, lf, lg = self.clf_terms(y, ydot)
        jc, jdc, w = self.contact_rows(domain, model)
        # cost as one stacked least-squares form 1/2 |R x + r|^2
        n_c = jc.shape[0]
        r = np.zeros((N_OUT + n_c + N_VAR + 3, N_VAR))
        rv = np.zeros(r.shape[0])
        c = math.sqrt(2.0 * p.w_output)
        r[:N_OUT, :NQ] = c * jy
        rv[:N_OUT] = c * (by - nu)
        r[N_OUT:N_OUT + n_c, :NQ] = w[:, None] * jc
        rv[N_OUT:N_OUT + n_c] = w * jdc
        s = math.sqrt(2.0 * p.sigma)
        r[N_OUT + n_c:N_OUT + n_c + N_VAR] = s * np.eye(N_VAR)
        rv[N_OUT + n_c:N_OUT + n_c + N_VAR] = -s * self.x_prev
        r[-3, DELTA] = math.sqrt(2.0 * p.rho)
        r[-2, SLACK.start] = r[-1, SLACK.start + 1] = math.sqrt(2.0 * p.w_barrier_slack)
        h = r.T @ r
        f = r.T @ rv
        buf = self.backend.buffers
        assert buf is not None
        # dynamics: D qdd - B u - J_p^T lambda = -H + J_f^T F_f
        buf.a_eq[:, :NQ] = model.D
        buf.a_eq[:, U] = -model.B
        buf.b_eq[:] = -model.H + model.J_f.T @ ff
        if stance:
            frame = CONTACT_POINT[domain]
            jp = model.J_h if frame == "sole" else model.frame_jacobian(frame)
            buf.a_eq[:, LAM] = -jp.T
            # F_z measured (insole); f_x free, held by the no-slip rows. The pitch moment is
            # the contact's: none about a point contact, within the sole in flat foot (the
            # insole's M_y is not imposed: with it the ankle torque would follow its own
            # reaction, docs/decisions/knee-ankle.md).
            my_lo, my_hi = (-self._toe_x * fz, -self._heel_x * fz) if domain == ContactDomain.FLAT else (0.0, 0.0)
            buf.lb[LAM] = (-INF, fz, my_lo)
            buf.ub[LAM] = (INF, fz, my_hi)
        else:
            buf.a_eq[:, LAM] = 0.0
            buf.lb[LAM] = buf.ub[LAM] = 0.0
        buf.lb[U], buf.ub[U] = -self.u_max, self.u_max
        windowed = self._limits is not None and self._slew_window(inputs, buf.lb, buf.ub)
        window = (buf.lb[U].copy(), buf.ub[U].copy()) if windowed else None
        buf.lb[DELTA], buf.ub[DELTA] = 0.0, INF
        # CLF: LfV + LgV (J_y qdd + b_y) <= -gamma/eps V + delta
        buf.a_in[0, :] = 0.0
        buf.a_in[0, :NQ] = lg @ jy
        buf.a_in[0, DELTA] = -1.0
        buf.b_in[0] = -self.rate * v - lf - float(lg @ by)
        self._barrier_rows(state, buf.a_in, buf.b_in, buf.lb, buf.ub)
        self.last_terms = (jy.copy(), by.copy(), nu.copy(), v, lf, lg.copy())
        res = self._solve(h, f)
        if res.x is None and windowed:
            # the window is a preference: daqp reports some narrow-box problems infeasible
            # (the problem itself is feasible: qdd is free), so solve on the full box
            self.slew_retries += 1
            buf.lb[U], buf.ub[U] = -self.u_max, self.u_max
            res = self._solve(h, f)
        if res.x is None:
            return self._fail(res.status, f"QP {res.status.name.lower()} ({self.backend.name})", res.solve_time_s)
        x = res.x
        if window is not None:
            # within the window: the solver's tolerance on a bound it planned to, or, after a
            # re-solve on the full box, what the safety layer would have made of it anyway
            np.clip(x[U], window[0], window[1], out=x[U])
        self.x_prev[:] = x
        self.last_x = x
        if self.barriers is not None:
            self._count_barrier(x, buf.a_in, buf.b_in)
        u = x[U]
        vdot = lf + float(lg @ (jy @ x[:NQ] + by))
        return ControllerOutput({"knee": float(u[0]), "ankle": float(u[1])}, clf_v=v, clf_vdot=vdot,
                                clf_bound=-self.rate * v, delta=float(x[DELTA]), qp_status=res.status,
                                qp_iterations=res.iterations, solve_time_s=res.solve_time_s,
                                desired_rad={"knee": float(yd[0]), "ankle": float(yd[1])},
                                desired_vel_rad_s={"knee": float(yd_dot[0]), "ankle": float(yd_dot[1])},
                                contact_domain=int(domain))


__all__ = ["CONTACT_FRAMES", "ContactDomain", "HeelToeGuard", "JointBarrier", "KneeAnkleIdClfQp",
           "KneeAnkleIdClfQpConfig", "daqp_without_reduction", "gait_top_speed"]
