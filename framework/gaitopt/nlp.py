"""Two-domain direct collocation of the amputee-prosthesis biped (HZD gait, paper section IV).

Domains, in cycle order: ``ps`` (prosthesis stance, human foot swinging) -> human foot strike ->
``hs`` (human stance, prosthesis swinging) -> prosthesis foot strike -> ``ps`` again, shifted one
stride forward. Each domain is transcribed by Hermite-Simpson collocation (separated form) on
``2 N + 1`` points (knots and midpoints) with state ``(q, qd)``, acceleration, joint torques and
the stance foot's ground wrench per point. The stance foot is a flat-foot contact (x, z, pitch:
the paper's three-dimensional holonomic constraint) with its centre of pressure kept inside the
sole. The formulation, its scaling and what was rejected: ``docs/decisions/gaitopt.md``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np
from pydantic import Field

from framework.config.base import StrictModel
from framework.config.device import DeviceSpec
from framework.config.models import SafetyConfig
from framework.config.subject import SubjectSpec
from framework.gait import bernstein_basis, bernstein_derivative_rows
from framework.gaitfit import (
    DETECTED_STANCE_FRACTION,
    NORMATIVE_STANCE_FRACTION,
    subject_thigh_scale,
    thigh_angle,
)
from framework.gaitopt.body import COORDINATES, IDX, NQ, Segments, biped_segments
from framework.gaitopt.dynamics import BipedDynamics, actuation_matrix, build_dynamics
from framework.model import GRAVITY_M_S2
from framework.normative import normative_angle
from framework.signals import FloatArray

DOMAINS: tuple[str, ...] = ("ps", "hs")
STANCE_SIDE = {"ps": "prosthesis", "hs": "human"}
SWING_SIDE = {"ps": "human", "hs": "prosthesis"}
NU = NQ - 3


class GaitOptOptions(StrictModel):
    """Every number the problem uses besides the subject, device and terrain files.
    Written down before the run (docs/decisions/gaitopt.md); part of the cache key."""

    intervals: int = Field(20, ge=2, le=80, description="Hermite-Simpson intervals per domain")
    bezier_degree: int = Field(6, ge=3, le=12, description="as configs/gaits/normative.yaml")
    terrain: str = Field("rubber_floor", description="configs/terrains/<name>: friction mu")
    stance_fraction: float = Field(DETECTED_STANCE_FRACTION, gt=0.4, lt=0.75,
                                   description="normative stance mapped onto the stance domain")
    weight_tracking: float = Field(1.0, ge=0.0, description="per rad^2, stride mean, per joint")
    weight_torso: float = Field(1.0, ge=0.0, description="per rad^2 of torso pitch from upright")
    weight_torque: float = Field(0.01, ge=0.0, description="per (torque / limit)^2, stride mean, per joint")
    #: Peak joint moments of adult level walking (Winter 1991, natural cadence) [verify], N m/kg.
    hip_moment_nm_kg: float = Field(1.2, gt=0.0)
    knee_moment_nm_kg: float = Field(1.0, gt=0.0)
    ankle_moment_nm_kg: float = Field(1.6, gt=0.0)
    #: Swing foot: heel and toe above 4 c tau (1 - tau); c about the minimum toe clearance of
    #: normal gait, 1-2 cm (Winter 1992) [verify].
    clearance_m: float = Field(0.015, ge=0.0, le=0.1)
    #: The phase variable (forward hip over the stance foot) must increase: hip speed floor.
    min_hip_speed_m_s: float = Field(0.05, ge=0.0)
    #: HZD virtual constraints: the prosthesis knee and ankle ARE Bezier curves of the phase
    #: (coefficients as NLP variables, the outputs' end rates hybrid invariant) instead of a
    #: Bezier fitted afterwards (False: the post-hoc fit; docs/decisions/gaitopt.md).
    virtual_constraints: bool = True
    #: Continuation into the virtual constraints (only with ``virtual_constraints``): solve the
    #: post-hoc problem from the normative guess, then the outputs as a penalty
    #: ``w x stride mean of y^2`` for each ``w`` in turn (warm started), then as the equality.
    #: Empty: the equality straight from the normative guess.
    continuation: list[float] = Field(default_factory=list)
    #: End the continuation with the outputs as an equality (False: the last penalty stage is
    #: the result; the output error it leaves is the reported fit error).
    final_equality: bool = True
    #: Smoothness: per (jerk / 1000 rad/s^3)^2 of the prosthesis knee and ankle, stride mean
    #: (finite differences of the collocated accelerations within a domain). 0: off.
    weight_jerk: float = Field(0.0, ge=0.0)
    #: The prosthesis knee and ankle motors' reflected inertia (rotor x ratio^2 from the device
    #: file: 0.17 / 0.37 kg m^2 for AMPRO3) on D's diagonal, as in the plant and the knee QP's
    #: model (third pass, docs/decisions/gaitopt.md). False: rigid links only (passes 1-2).
    armature: bool = True
    #: The prosthesis joints' range is the device's less the safety layer's soft-limit margin
    #: (``safety.joint_limit_margin_rad``, its default): inside the margin the loop's joint-limit
    #: guard acts, so a gait planned there is a planned safety action (third pass,
    #: docs/decisions/gaitopt.md). 0: the device's hard range (passes 1-2).
    joint_limit_margin_rad: float = Field(SafetyConfig.model_fields["joint_limit_margin_rad"].default,
                                          ge=0.0, le=0.2)
    #: Contact model: "flat_foot" (two domains, the paper's) or "multicontact" (four domains: heel
    #: rocker and toe roll with double support; framework/gaitopt/multicontact.py, post-hoc curves).
    contact_model: Literal["flat_foot", "multicontact"] = "flat_foot"
    #: Hermite-Simpson intervals of each double-support domain (multicontact only).
    double_support_intervals: int = Field(6, ge=1, le=40)
    tol: float = Field(1e-6, gt=0.0)
    constraint_tol: float = Field(1e-6, gt=0.0)
    max_iter: int = Field(1500, ge=1)
    max_cpu_s: float = Field(540.0, gt=0.0, description="IPOPT CPU and wall-time limit (10 min budget)")


@dataclass(frozen=True)
class Problem:
    subject: SubjectSpec
    device: DeviceSpec
    friction: float
    options: GaitOptOptions
    segments: Segments
    dyn: BipedDynamics

    @property
    def step_time_s(self) -> float:
        return 60.0 / self.subject.cadence_steps_min

    @property
    def stride_m(self) -> float:
        return self.subject.walking_speed_m_s * 2.0 * self.step_time_s

    @property
    def weight_n(self) -> float:
        return self.segments.tree.total_mass_kg * GRAVITY_M_S2

    def torque_limits(self) -> FloatArray:
        m = self.subject.mass_kg
        o = self.options
        j = self.device.joints
        return np.array([o.hip_moment_nm_kg * m, o.knee_moment_nm_kg * m, o.ankle_moment_nm_kg * m,
                         o.hip_moment_nm_kg * m, j.knee.torque_limit_nm, j.ankle.torque_limit_nm])


def make_problem(subject: SubjectSpec, device: DeviceSpec, friction: float,
                 options: GaitOptOptions) -> Problem:
    seg = biped_segments(subject, device, options.armature)
    return Problem(subject, device, friction, options, seg, build_dynamics(seg.tree))


# --------------------------------------------------------------------------- normative targets

def cycle_fractions(domain: str, tau: FloatArray, sigma: float) -> tuple[FloatArray, FloatArray]:
    """(prosthesis s, human s): each leg's normative stance [0, sigma] spans its stance domain,
    its swing [sigma, 1] the other domain."""
    stance = sigma * tau
    swing = sigma + (1.0 - sigma) * tau
    return (stance, swing) if domain == "ps" else (swing, stance)


def targets(problem: Problem, domain: str, tau: FloatArray) -> FloatArray:
    """Normative joint angles (rows: torso, then the six joints as thigh-absolute hip targets)."""
    sigma = problem.options.stance_fraction
    s_p, s_h = cycle_fractions(domain, tau, sigma)
    scale = subject_thigh_scale(problem.subject, problem.device, NORMATIVE_STANCE_FRACTION)
    out = np.zeros((7, len(tau)))
    out[1] = thigh_angle(s_h, scale)       # human thigh flexion (absolute)
    out[2] = normative_angle("knee", s_h)
    out[3] = normative_angle("ankle", s_h)
    out[4] = thigh_angle(s_p, scale)       # residual thigh flexion (absolute)
    out[5] = normative_angle("knee", s_p)
    out[6] = normative_angle("ankle", s_p)
    return out


def tracked(q: Any) -> Any:
    """The tracked quantities of ``q`` (same rows as :func:`targets`): torso pitch, absolute
    thigh flexion (hip angle minus torso pitch: thigh pitch = torso pitch - hip), knee, ankle."""
    return ca.vertcat(q[2], q[3] - q[2], q[4], q[5], q[6] - q[2], q[7], q[8])


# --------------------------------------------------------------------------- the NLP

class _Layout:
    """Slices of one flat decision vector."""

    def __init__(self) -> None:
        self.size = 0
        self.blocks: dict[str, tuple[int, tuple[int, int]]] = {}

    def add(self, name: str, rows: int, cols: int) -> None:
        self.blocks[name] = (self.size, (rows, cols))
        self.size += rows * cols

    def view(self, x: Any, name: str) -> Any:
        start, (rows, cols) = self.blocks[name]
        return ca.reshape(x[start:start + rows * cols], rows, cols)

    def put(self, vec: FloatArray, name: str, value: FloatArray) -> None:
        start, (rows, cols) = self.blocks[name]
        vec[start:start + rows * cols] = np.asarray(value, dtype=float).reshape(rows, cols).ravel(order="F")

    def get(self, vec: FloatArray, name: str) -> FloatArray:
        start, (rows, cols) = self.blocks[name]
        return np.asarray(vec[start:start + rows * cols]).reshape(cols, rows).T


@dataclass
class _Constraints:
    exprs: list[Any] = field(default_factory=list)
    lower: list[FloatArray] = field(default_factory=list)
    upper: list[FloatArray] = field(default_factory=list)
    groups: list[tuple[str, int, int]] = field(default_factory=list)
    size: int = 0

    def add(self, group: str, expr: Any, lo: float | FloatArray = 0.0, hi: float | FloatArray = 0.0) -> None:
        e = ca.vec(expr)
        n = int(e.shape[0])
        self.exprs.append(e)
        self.lower.append(np.broadcast_to(np.asarray(lo, dtype=float), (n,)).copy())
        self.upper.append(np.broadcast_to(np.asarray(hi, dtype=float), (n,)).copy())
        self.groups.append((group, self.size, n))
        self.size += n


@dataclass
class Solution:
    status: str
    success: bool
    iterations: int
    solve_time_s: float
    build_time_s: float
    cost_terms: dict[str, float]
    residuals: dict[str, float]
    times: dict[str, FloatArray]
    q: dict[str, FloatArray]
    qd: dict[str, FloatArray]
    qdd: dict[str, FloatArray]
    u: dict[str, FloatArray]
    wrench: dict[str, FloatArray]
    impulse: dict[str, FloatArray]
    post_impact_qd: dict[str, FloatArray]
    #: The curves' coefficients when they are NLP variables (virtual constraints), per domain.
    alpha: dict[str, FloatArray] = field(default_factory=dict)
    #: Every IPOPT run of the chain (post-hoc, penalty stages, equality) in order.
    stages: list[dict[str, Any]] = field(default_factory=list)


def _bounds(problem: Problem) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Box bounds on q, qd, qdd (q: anatomical ranges of motion; prosthesis: the device's)."""
    j = problem.device.joints
    m = problem.options.joint_limit_margin_rad
    q_lo = np.array([-np.inf, 0.3, -0.6, -0.8, -0.05, -0.7, -0.8, j.knee.position_min_rad + m,
                     j.ankle.position_min_rad + m])
    q_hi = np.array([np.inf, 1.5, 0.6, 1.2, 2.0, 0.6, 1.2, j.knee.position_max_rad - m,
                     j.ankle.position_max_rad - m])
    v_hi = np.array([5.0, 5.0, 10.0, 15.0, 15.0, 15.0, 15.0, j.knee.velocity_max_rad_s,
                     j.ankle.velocity_max_rad_s])
    a_hi = np.full(NQ, 500.0)
    return np.vstack([q_lo, q_hi]), v_hi, a_hi


def build_nlp(problem: Problem) -> tuple[dict[str, Any], dict[str, Any], _Layout, _Constraints]:
    """The NLP in CasADi form: ({x, f, g}, bounds and initial guess, layout, constraint groups)."""
    o = problem.options
    n = o.intervals
    pts = 2 * n + 1
    t_step = problem.step_time_s
    h = t_step / n
    dyn = problem.dyn
    wn = problem.weight_n
    u_max = problem.torque_limits()
    b = actuation_matrix()
    mu = problem.friction
    tree = problem.segments.tree
    frame_index = {name: i for i, name in enumerate(dyn.frame_names)}

    lay = _Layout()
    for d in DOMAINS:
        for name, rows in (("q", NQ), ("v", NQ), ("a", NQ), ("u", NU), ("lam", 3)):
            lay.add(f"{d}_{name}", rows, pts)
    deg = o.bezier_degree
    if o.virtual_constraints:
        for d in DOMAINS:
            lay.add(f"{d}_alpha", 2, deg + 1)
    for d in DOMAINS:  # impact at the end of domain d (into the other one)
        lay.add(f"{d}_vplus", NQ, 1)
        lay.add(f"{d}_impulse", 3, 1)
    x = ca.MX.sym("x", lay.size)
    g = _Constraints()

    # Batched functions over the points of a domain.
    q_s, v_s, a_s, u_s, l_s = (ca.SX.sym(s, r) for s, r in (("q", NQ), ("v", NQ), ("a", NQ),
                                                              ("u", NU), ("l", 3)))
    mass_m = dyn.mass_matrix(q_s)
    bias = dyn.bias(q_s, v_s)
    dyn_fun: dict[str, ca.Function] = {}
    acc_fun: dict[str, ca.Function] = {}
    hol_fun: dict[str, ca.Function] = {}
    vel_fun: dict[str, ca.Function] = {}
    for side in ("human", "prosthesis"):
        _, jc, jdqd = dyn.contact[side](q_s, v_s)
        # Scaled: torques by their limits, the wrench by body weight, residual by body weight.
        res = (mass_m @ a_s + bias - b @ (u_max * u_s) - jc.T @ (wn * l_s)) / wn
        dyn_fun[side] = ca.Function(f"dyn_{side}", [q_s, v_s, a_s, u_s, l_s], [res]).map(pts)
        acc_fun[side] = ca.Function(f"acc_{side}", [q_s, v_s, a_s], [jc @ a_s + jdqd])
        hol_fun[side] = ca.Function(f"hol_{side}", [q_s], [dyn.contact[side](q_s, v_s)[0]]).map(pts)
        vel_fun[side] = ca.Function(f"vel_{side}", [q_s, v_s], [jc @ v_s]).map(pts)
    pts_fun = dyn.points.map(pts)
    xi = ca.SX.sym("xi", NQ)
    track_fun = ca.Function("track", [xi], [tracked(xi)]).map(pts)

    tau = np.linspace(0.0, 1.0, pts)
    ts = ca.SX.sym("tau")
    bern_fun = ca.Function("bernstein", [ts], [ca.vertcat(*[
        math.comb(o.bezier_degree, k) * ts**k * (1 - ts) ** (o.bezier_degree - k)
        for k in range(o.bezier_degree + 1)])]).map(pts)
    simpson = np.ones(pts)
    simpson[1:-1:2] = 4.0
    simpson[2:-1:2] = 2.0
    simpson *= (h / 2.0) / 3.0  # Simpson on the half-interval grid
    stride_time = 2.0 * t_step
    cost_track: Any = 0.0
    cost_torso: Any = 0.0
    cost_torque: Any = 0.0
    cost_outputs: Any = 0.0
    cost_jerk: Any = 0.0
    penalty = ca.MX.sym("w") if o.virtual_constraints else ca.MX(0, 1)
    w_joint = np.array([0.0, 1, 1, 1, 1, 1, 1]) * o.weight_tracking
    w_joint[0] = o.weight_torso
    for d in DOMAINS:
        q, v, a = lay.view(x, f"{d}_q"), lay.view(x, f"{d}_v"), lay.view(x, f"{d}_a")
        u, lam = lay.view(x, f"{d}_u"), lay.view(x, f"{d}_lam")
        st, sw = STANCE_SIDE[d], SWING_SIDE[d]
        g.add("dynamics", dyn_fun[st](q, v, a, u, lam))
        # Holonomic stance contact at position and velocity level on the knots (the foot stays
        # where it landed and at rest; the wrench is whatever keeps it there), at acceleration
        # level on the first point only (which fixes that point's wrench). The first knot's
        # position and velocity come from the strike and the impact. Every level on every point
        # would over-determine the collocation equations (docs/decisions/gaitopt.md).
        hq = hol_fun[st](q)[:, 0::2]
        g.add("contact", hq[:, 1:] - ca.repmat(hq[:, 0], 1, n))
        g.add("contact", vel_fun[st](q, v)[:, 2::2])
        g.add("contact", acc_fun[st](q[:, 0], v[:, 0], a[:, 0]))
        k0, k1, km = slice(0, pts - 1, 2), slice(2, pts, 2), slice(1, pts, 2)
        g.add("collocation", q[:, km] - (q[:, k0] + q[:, k1]) / 2 - h / 8 * (v[:, k0] - v[:, k1]))
        g.add("collocation", v[:, km] - (v[:, k0] + v[:, k1]) / 2 - h / 8 * (a[:, k0] - a[:, k1]))
        g.add("collocation", q[:, k1] - q[:, k0] - h / 6 * (v[:, k0] + 4 * v[:, km] + v[:, k1]))
        g.add("collocation", v[:, k1] - v[:, k0] - h / 6 * (a[:, k0] + 4 * a[:, km] + a[:, k1]))
        # Ground wrench: unilateral, friction cone, centre of pressure on the sole.
        fx, fz, my = lam[0, :], lam[1, :], lam[2, :]
        g.add("unilateral", fz, 0.0, np.inf)
        g.add("friction", ca.vertcat(mu * fz - fx, mu * fz + fx), 0.0, np.inf)
        g.add("cop", ca.vertcat(-my - tree.foot_heel_x[st] * fz, tree.foot_toe_x[st] * fz + my), 0.0, np.inf)
        # Swing foot clearance: heel and toe above the parabola 4 c tau (1 - tau).
        p = pts_fun(q)  # 2 x (frames * points), point-major
        nf = len(dyn.frame_names)
        lift = 4.0 * o.clearance_m * tau * (1.0 - tau)
        for point in ("heel", "toe"):
            z = p[1, ca.Slice(frame_index[f"{sw}_{point}"], nf * pts, nf)]
            g.add("clearance", z[1:-1] - lift[1:-1].reshape(1, -1), 0.0, np.inf)
        # Phase variable monotonic: the hip moves forward.
        g.add("phase", v[0, :], o.min_hip_speed_m_s, np.inf)
        # Foot strike at the end: swing sole flat on the ground, moving down.
        hs_end, _, _ = dyn.contact[sw](q[:, -1], v[:, -1])
        g.add("strike", hs_end[1:3])
        _, jsw, _ = dyn.contact[sw](q[:, -1], v[:, -1])
        g.add("strike", (jsw @ v[:, -1])[1], -np.inf, 0.0)
        # Impact: plastic, impulse through the new stance foot; the old one lifts off.
        vplus, imp = lay.view(x, f"{d}_vplus"), lay.view(x, f"{d}_impulse")
        m_end = dyn.mass_matrix(q[:, -1])
        g.add("impact", (m_end @ (vplus - v[:, -1]) - jsw.T @ (wn * imp)) / wn)
        g.add("impact", jsw @ vplus)
        g.add("impact_impulse", ca.vertcat(imp[1], mu * imp[1] - imp[0], mu * imp[1] + imp[0]), 0.0, np.inf)
        pv = dyn.point_velocities(q[:, -1], vplus)
        g.add("liftoff", ca.vertcat(pv[1, frame_index[f"{st}_heel"]], pv[1, frame_index[f"{st}_toe"]]),
              0.0, np.inf)
        wt = ca.DM(simpson / stride_time)
        if o.virtual_constraints:
            # Outputs y = q_joint - B(tau, alpha) = 0 on every point; stance tau is the forward
            # hip over the prosthesis sole, non-stance tau the time. The bounds of this group
            # are switched off for a penalty stage of the continuation (solve()).
            joints = [IDX["prosthesis_knee"], IDX["prosthesis_ankle"]]
            if d == "ps":
                hx = q[0, :] - hol_fun["prosthesis"](q)[0, :]
                span = hx[-1] - hx[0]
                tau_d = (hx - hx[0]) / span
                vs = vel_fun["prosthesis"](q, v)
                rate0 = (v[0, 0] - vs[0, 0]) / span
                rate1 = (v[0, -1] - vs[0, -1]) / span
            else:
                tau_d = ca.DM(tau).T
                rate0 = rate1 = 1.0 / t_step
            basis = bern_fun(tau_d)  # (deg + 1) x pts
            alpha = lay.view(x, f"{d}_alpha")
            y = q[joints, :] - alpha @ basis
            g.add("outputs", y)
            # Hybrid invariance made exact: each output's rate at both ends of the domain is
            # the curve's (dB/dtau dtau/dt), so the curves carry the impact map's jump.
            g.add("output_ends", ca.vertcat(v[joints, 0] - deg * (alpha[:, 1] - alpha[:, 0]) * rate0,
                                            v[joints, -1] - deg * (alpha[:, deg] - alpha[:, deg - 1]) * rate1))
            cost_outputs += ca.sum1(ca.sum2((y**2) * ca.repmat(wt.T, 2, 1)))
        if o.weight_jerk > 0.0:
            # Prosthesis knee and ankle jerk on the half-interval grid, per 1000 rad/s^3.
            jerk = (a[[IDX["prosthesis_knee"], IDX["prosthesis_ankle"]], 1:]
                    - a[[IDX["prosthesis_knee"], IDX["prosthesis_ankle"]], :-1]) / (h / 2.0) / 1000.0
            cost_jerk += o.weight_jerk * ca.sum1(ca.sum2(jerk**2)) * (h / 2.0) / stride_time
        # Costs (stride means).
        err = track_fun(q) - ca.DM(targets(problem, d, tau))
        cost_track += ca.sum1(ca.DM(w_joint[1:]) * ca.sum2((err[1:, :] ** 2) * ca.repmat(wt.T, 6, 1)))
        cost_torso += w_joint[0] * ca.sum2((err[0, :] ** 2) * wt.T)
        cost_torque += o.weight_torque * ca.sum1(ca.sum2((u**2) * ca.repmat(wt.T, NU, 1)))
    # Continuity through the impacts and periodicity one stride on.
    q_ps, v_ps = lay.view(x, "ps_q"), lay.view(x, "ps_v")
    q_hs, v_hs = lay.view(x, "hs_q"), lay.view(x, "hs_v")
    g.add("continuity", q_hs[:, 0] - q_ps[:, -1])
    g.add("continuity", v_hs[:, 0] - lay.view(x, "ps_vplus"))
    shift = np.zeros(NQ)
    shift[0] = problem.stride_m
    g.add("periodicity", q_ps[:, 0] - (q_hs[:, -1] - shift))
    g.add("periodicity", v_ps[:, 0] - lay.view(x, "hs_vplus"))
    # The prosthesis stance foot at the origin, flat (removes the translation; at rest by the
    # impact above).
    h0, _, _ = dyn.contact["prosthesis"](q_ps[:, 0], v_ps[:, 0])
    g.add("contact", h0)
    total = cost_track + cost_torso + cost_torque + cost_jerk
    if o.virtual_constraints:
        total = total + penalty * cost_outputs
    nlp = {"x": x, "f": total, "g": ca.vertcat(*g.exprs), "p": penalty}
    terms = ca.Function("terms", [x], [cost_track, cost_torso, cost_torque, cost_jerk, cost_outputs])
    lbx, ubx = _box(problem, lay)
    x0 = initial_guess(problem, lay)
    extra = {"lbx": lbx, "ubx": ubx, "lbg": np.concatenate(g.lower), "ubg": np.concatenate(g.upper),
             "x0": x0, "terms": terms}
    return nlp, extra, lay, g


def _box(problem: Problem, lay: _Layout) -> tuple[FloatArray, FloatArray]:
    pts = 2 * problem.options.intervals + 1
    lo = np.full(lay.size, -np.inf)
    hi = np.full(lay.size, np.inf)
    qb, vb, ab = _bounds(problem)
    for d in DOMAINS:
        put_state_bounds(lay, lo, hi, d, pts, (qb, vb, ab))
        lay.put(lo, f"{d}_lam", np.repeat(np.array([[-2.0], [0.0], [-1.0]]), pts, 1))
        lay.put(hi, f"{d}_lam", np.repeat(np.array([[2.0], [4.0], [1.0]]), pts, 1))
        lay.put(lo, f"{d}_vplus", -vb)
        lay.put(hi, f"{d}_vplus", vb)
        lay.put(lo, f"{d}_impulse", np.array([-1.0, 0.0, -1.0]))
        lay.put(hi, f"{d}_impulse", np.array([1.0, 1.0, 1.0]))
    return lo, hi


# --------------------------------------------------------------------------- initial guess

def _stance_pose(problem: Problem, domain: str, tau: FloatArray, origin_x: float) -> FloatArray:
    """Normative angles, torso upright, stance foot flat at ``origin_x``: the kinematic guess."""
    tg = targets(problem, domain, tau)
    q = np.zeros((NQ, len(tau)))
    q[IDX["human_hip"]] = tg[1]
    q[IDX["human_knee"]] = tg[2]
    q[IDX["human_ankle"]] = tg[3]
    q[IDX["residual_hip"]] = tg[4]
    q[IDX["prosthesis_knee"]] = tg[5]
    q[IDX["prosthesis_ankle"]] = tg[6]
    side = STANCE_SIDE[domain]
    hip, knee, ankle = (IDX[f"{'residual' if side == 'prosthesis' else 'human'}_hip"],
                        IDX[f"{side}_knee"], IDX[f"{side}_ankle"])
    # foot pitch = -hip + knee - ankle = 0 with the torso upright
    q[ankle] = -q[hip] + q[knee]
    lo, hi = _bounds(problem)[0]
    q[3:] = np.clip(q[3:], lo[3:, None] + 1e-3, hi[3:, None] - 1e-3)
    q[ankle] = np.clip(-q[hip] + q[knee], lo[ankle] + 1e-3, hi[ankle] - 1e-3)
    q[knee] = q[hip] + q[ankle]  # keep the foot flat if the ankle was clipped
    for i in range(len(tau)):
        h, _, _ = problem.dyn.contact[side](q[:, i], np.zeros(NQ))
        sole = np.array(h).ravel()
        q[0, i] += origin_x - sole[0]
        q[1, i] -= sole[1]
    return q


def initial_guess(problem: Problem, lay: _Layout) -> FloatArray:
    o = problem.options
    pts = 2 * o.intervals + 1
    tau = np.linspace(0.0, 1.0, pts)
    t = tau * problem.step_time_s
    x0 = np.zeros(lay.size)
    origins = {"ps": 0.0, "hs": 0.5 * problem.stride_m}
    for d in DOMAINS:
        q = _stance_pose(problem, d, tau, origins[d])
        v = np.gradient(q, t, axis=1)
        a = np.gradient(v, t, axis=1)
        lay.put(x0, f"{d}_q", q)
        lay.put(x0, f"{d}_v", np.clip(v, -4.0, 4.0))
        lay.put(x0, f"{d}_a", np.clip(a, -100.0, 100.0))
        lay.put(x0, f"{d}_lam", np.repeat(np.array([[0.0], [1.0], [0.0]]), pts, 1))
        lay.put(x0, f"{d}_vplus", np.clip(v[:, 0], -4.0, 4.0))
        if o.virtual_constraints:
            if d == "ps":
                hx = q[0] - np.array([float(problem.dyn.contact["prosthesis"](q[:, i], np.zeros(NQ))[0][0])
                                      for i in range(pts)])
                tau_d = (hx - hx[0]) / (hx[-1] - hx[0])
            else:
                tau_d = tau
            basis = np.array([math.comb(o.bezier_degree, k) * tau_d**k * (1 - tau_d) ** (o.bezier_degree - k)
                              for k in range(o.bezier_degree + 1)])
            rows = q[[IDX["prosthesis_knee"], IDX["prosthesis_ankle"]]]
            alpha = np.linalg.lstsq(basis.T, rows.T, rcond=None)[0].T
            lay.put(x0, f"{d}_alpha", alpha)
            # start on the outputs' surface
            q[[IDX["prosthesis_knee"], IDX["prosthesis_ankle"]]] = alpha @ basis
            lay.put(x0, f"{d}_q", q)
    return x0


# --------------------------------------------------------------------------- solve

def fit_bezier(tau: FloatArray, y: FloatArray, degree: int, rate0: float, rate1: float,
               yd0: float, yd1: float) -> FloatArray:
    """Least-squares Bezier of ``y(tau)`` whose ends equal the trajectory's ends in value and in
    velocity (``dB/dtau * dtau/dt`` = the joint rate just after / before the impacts), so the
    outputs carry the impact map's jump exactly (hybrid invariance of the first two coefficients
    at each end)."""
    a = bernstein_basis(degree, tau)
    v0, v1, d0, d1 = bernstein_derivative_rows(degree)
    c = np.vstack([v0, v1, rate0 * d0, rate1 * d1])
    d = np.array([y[0], y[-1], yd0, yd1])
    n = degree + 1
    kkt = np.zeros((n + 4, n + 4))
    kkt[:n, :n] = 2.0 * a.T @ a
    kkt[:n, n:] = c.T
    kkt[n:, :n] = c
    rhs = np.concatenate([2.0 * a.T @ y, d])
    return np.asarray(np.linalg.solve(kkt, rhs)[:n])


def hip_phase(problem: Problem, q: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray, float, float]:
    """(tau, dtau/dt, x_start, x_end) of prosthesis stance over the forward hip position: the
    hip joint centre (the base origin) relative to the prosthesis sole point."""
    x = np.empty(q.shape[1])
    xd = np.empty(q.shape[1])
    for i in range(q.shape[1]):
        h, j, _ = problem.dyn.contact["prosthesis"](q[:, i], v[:, i])
        x[i] = q[0, i] - float(h[0])
        xd[i] = v[0, i] - float((j @ v[:, i])[0])
    x0, x1 = float(x[0]), float(x[-1])
    return (x - x0) / (x1 - x0), xd / (x1 - x0), x0, x1


def domain_phase(problem: Problem, domain: str, q: FloatArray, v: FloatArray) -> tuple[FloatArray, float, float]:
    """(tau, dtau/dt at the start, at the end) of a domain's curves: stance over the hip
    position, non-stance over time."""
    if domain == "ps":
        tau, rate, _, _ = hip_phase(problem, q, v)
        return tau, float(rate[0]), float(rate[-1])
    t_step = problem.step_time_s
    return np.linspace(0.0, 1.0, q.shape[1]), 1.0 / t_step, 1.0 / t_step


def fitted_alpha(problem: Problem, domain: str, q: FloatArray, v: FloatArray) -> FloatArray:
    """2 x (degree + 1): the invariant-ends Bezier fit of the prosthesis knee and ankle."""
    tau, r0, r1 = domain_phase(problem, domain, q, v)
    deg = problem.options.bezier_degree
    return np.array([fit_bezier(tau, q[i], deg, r0, r1, float(v[i, 0]), float(v[i, -1]))
                     for i in (IDX["prosthesis_knee"], IDX["prosthesis_ankle"])])


@dataclass
class _Run:
    x: FloatArray
    g: FloatArray
    f: float
    status: str
    success: bool
    iterations: int
    time_s: float


def _ipopt(solver: Any, extra: dict[str, Any], x0: FloatArray, penalty: float | None,
           lbg: FloatArray, ubg: FloatArray) -> _Run:
    t1 = time.perf_counter()
    args: dict[str, Any] = {"x0": x0, "lbx": extra["lbx"], "ubx": extra["ubx"], "lbg": lbg, "ubg": ubg}
    if penalty is not None:
        args["p"] = penalty
    sol = solver(**args)
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    return _Run(np.array(sol["x"]).ravel(), np.array(sol["g"]).ravel(), float(sol["f"]), status,
                bool(stats.get("success", False)) and status == "Solve_Succeeded",
                int(stats.get("iter_count", -1)), time.perf_counter() - t1)


def _solver(nlp: dict[str, Any], o: GaitOptOptions, print_level: int, budget_s: float) -> Any:
    opts: dict[str, Any] = {
        "ipopt.print_level": print_level, "print_time": False, "ipopt.sb": "yes",
        "ipopt.tol": o.tol, "ipopt.constr_viol_tol": o.constraint_tol,
        "ipopt.max_iter": o.max_iter, "ipopt.max_cpu_time": budget_s, "ipopt.max_wall_time": budget_s,
        "ipopt.linear_solver": "mumps", "ipopt.mu_strategy": "adaptive",
        "ipopt.nlp_scaling_method": "gradient-based", "expand": True,
    }
    return ca.nlpsol("gait", "ipopt", nlp, opts)


def solve(problem: Problem, print_level: int = 0, warm: Solution | None = None) -> Solution:
    """Solve from the normative guess; with ``virtual_constraints`` and a ``continuation``, the
    post-hoc problem first, then the penalty stages and the equality, each warm started from the
    one before (every stage in ``Solution.stages``). ``warm``: start from this trajectory instead
    (a stored optimum of a neighbouring problem, :func:`solution_from_trajectory`; no continuation)."""
    t0 = time.perf_counter()
    o = problem.options
    stages: list[dict[str, Any]] = []
    base: Solution | None = warm
    if warm is None and o.virtual_constraints and o.continuation:
        base = solve(Problem(problem.subject, problem.device, problem.friction,
                             o.model_copy(update={"virtual_constraints": False, "continuation": []}),
                             problem.segments, problem.dyn), print_level)
        stages.extend(base.stages)
        if not base.success:
            return base
    t_build = time.perf_counter()
    nlp, extra, lay, g = build_nlp(problem)
    x_start = None if base is None else _warm_start(problem, lay, base)
    solver = _solver(nlp, o, print_level, max(o.max_cpu_s - (time.perf_counter() - t0), 1.0))
    build = time.perf_counter() - t_build + (0.0 if base is None or warm is not None else base.build_time_s)
    x0 = extra["x0"] if x_start is None else x_start
    lbg, ubg = extra["lbg"], extra["ubg"]
    free_lbg, free_ubg = lbg.copy(), ubg.copy()
    for group, start, size in g.groups:
        if group == "outputs":
            free_lbg[start:start + size], free_ubg[start:start + size] = -np.inf, np.inf
    plan: list[float | None] = [None]
    if o.virtual_constraints and warm is not None:
        plan = [0.0]  # the equality straight from the stored trajectory
    elif o.virtual_constraints:
        plan = [*o.continuation, 0.0] if o.final_equality or not o.continuation else list(o.continuation)
    out_rows = np.concatenate([np.arange(start, start + size) for group, start, size in g.groups
                               if group == "outputs"] or [np.zeros(0, dtype=int)])
    run: _Run | None = None
    for k, w in enumerate(plan):
        last = k == len(plan) - 1
        equality = last and w is not None and (o.final_equality or not o.continuation)
        used = (lbg, ubg) if equality or w is None else (free_lbg, free_ubg)
        run = _ipopt(solver, extra, x0, w, *used)
        terms = [float(t) for t in extra["terms"](run.x)]
        stages.append({"stage": "equality" if equality else ("penalty" if w is not None else "post_hoc"),
                       "penalty": w, "status": run.status, "iterations": run.iterations,
                       "time_s": run.time_s, "cost": terms[0] + terms[1] + terms[2],
                       "output_rms_rad": math.sqrt(terms[4] / 2.0),
                       "output_max_rad": float(np.abs(run.g[out_rows]).max(initial=0.0))})
        x0 = run.x
        if not run.success and not last:
            break  # a failed stage ends the chain (reported)
    assert run is not None
    return _solution(problem, lay, g, extra, run, used, stages, build, time.perf_counter() - t0 - build)


def solution_from_trajectory(trajectory: dict[str, Any]) -> Solution:
    """A report's ``trajectory`` (command.build_outputs) as a :class:`Solution` to warm start
    from; its layout must be this problem's (same coordinates and points per domain)."""
    if list(trajectory.get("coordinates", [])) != list(COORDINATES):
        raise ValueError(f"trajectory coordinates {trajectory.get('coordinates')} are not {list(COORDINATES)}")
    after = {v["after"]: v for v in trajectory["impacts"].values()}
    return stored_solution(trajectory["domains"], after, DOMAINS)


def stored_solution(domains: dict[str, Any], impacts: dict[str, Any], order: tuple[str, ...]) -> Solution:
    """A stored trajectory's points (``domains``) and the impact at the end of each domain
    (``impacts``, by the domain it ends) as a :class:`Solution`, for the domains in ``order``."""

    def arr(d: str, k: str) -> FloatArray:
        return np.asarray(domains[d][k], dtype=np.float64)

    return Solution(status="stored", success=True, iterations=0, solve_time_s=0.0, build_time_s=0.0,
                    cost_terms={}, residuals={}, times={d: arr(d, "t_s") for d in order},
                    q={d: arr(d, "q") for d in order}, qd={d: arr(d, "qd") for d in order},
                    qdd={d: arr(d, "qdd") for d in order}, u={d: arr(d, "torque_nm") for d in order},
                    wrench={d: arr(d, "ground_wrench") for d in order},
                    impulse={d: np.asarray(impacts[d]["impulse"], dtype=np.float64) for d in order},
                    post_impact_qd={d: np.asarray(impacts[d]["qd_plus"], dtype=np.float64) for d in order})


def put_state_bounds(lay: _Layout, lo: FloatArray, hi: FloatArray, domain: str, pts: int,
                     bounds: tuple[FloatArray, FloatArray, FloatArray]) -> None:
    """One domain's joint, velocity, acceleration and (scaled) torque bounds on its ``pts``
    collocation points; ``bounds`` as :func:`_bounds` returns them."""
    qb, vb, ab = bounds
    d = domain
    lay.put(lo, f"{d}_q", np.repeat(qb[0][:, None], pts, 1))
    lay.put(hi, f"{d}_q", np.repeat(qb[1][:, None], pts, 1))
    lay.put(lo, f"{d}_v", np.repeat(-vb[:, None], pts, 1))
    lay.put(hi, f"{d}_v", np.repeat(vb[:, None], pts, 1))
    lay.put(lo, f"{d}_a", np.repeat(-ab[:, None], pts, 1))
    lay.put(hi, f"{d}_a", np.repeat(ab[:, None], pts, 1))
    lay.put(lo, f"{d}_u", -np.ones((NU, pts)))
    lay.put(hi, f"{d}_u", np.ones((NU, pts)))


def put_domain_start(problem: Problem, lay: _Layout, x0: FloatArray, domain: str, base: Solution) -> None:
    """One domain of a stored solution into ``x0``, scaled as the NLP's variables are."""
    d, wn = domain, problem.weight_n
    lay.put(x0, f"{d}_q", base.q[d])
    lay.put(x0, f"{d}_v", base.qd[d])
    lay.put(x0, f"{d}_a", base.qdd[d])
    lay.put(x0, f"{d}_u", base.u[d] / problem.torque_limits()[:, None])
    lay.put(x0, f"{d}_lam", base.wrench[d] / wn)
    lay.put(x0, f"{d}_vplus", base.post_impact_qd[d])
    lay.put(x0, f"{d}_impulse", base.impulse[d] / wn)


def _warm_start(problem: Problem, lay: _Layout, base: Solution) -> FloatArray:
    """The post-hoc solution in the virtual-constraint layout, coefficients by the invariant-ends
    fit (scaled variables as the NLP has them)."""
    x0 = np.zeros(lay.size)
    for d in DOMAINS:
        put_domain_start(problem, lay, x0, d, base)
        if problem.options.virtual_constraints:
            lay.put(x0, f"{d}_alpha", fitted_alpha(problem, d, base.q[d], base.qd[d]))
    return x0


def _solution(problem: Problem, lay: _Layout, g: _Constraints, extra: dict[str, Any], run: _Run,
              bounds: tuple[FloatArray, FloatArray], stages: list[dict[str, Any]], build: float, solve_time: float) -> Solution:
    o = problem.options
    xv, gv = run.x, run.g
    # Residuals against the bounds of the last run (a penalty stage leaves the outputs free:
    # their error is the reported fit error, not a residual).
    viol = np.maximum(np.maximum(bounds[0] - gv, gv - bounds[1]), 0.0)
    residuals: dict[str, float] = {}
    for group, start, size in g.groups:
        residuals[group] = max(residuals.get(group, 0.0), float(viol[start:start + size].max(initial=0.0)))
    lo, hi = extra["lbx"], extra["ubx"]
    residuals["bounds"] = float(np.maximum(np.maximum(lo - xv, xv - hi), 0.0).max())
    terms = [float(v) for v in extra["terms"](xv)]
    pts = 2 * o.intervals + 1
    tau = np.linspace(0.0, 1.0, pts)
    u_max = problem.torque_limits()
    wn = problem.weight_n
    out: dict[str, dict[str, FloatArray]] = {k: {} for k in ("t", "q", "v", "a", "u", "lam", "imp", "vplus",
                                                             "alpha")}
    for i, d in enumerate(DOMAINS):
        out["t"][d] = tau * problem.step_time_s + i * problem.step_time_s
        out["q"][d] = lay.get(xv, f"{d}_q")
        out["v"][d] = lay.get(xv, f"{d}_v")
        out["a"][d] = lay.get(xv, f"{d}_a")
        out["u"][d] = lay.get(xv, f"{d}_u") * u_max[:, None]
        out["lam"][d] = lay.get(xv, f"{d}_lam") * wn
        out["imp"][d] = lay.get(xv, f"{d}_impulse").ravel() * wn
        out["vplus"][d] = lay.get(xv, f"{d}_vplus").ravel()
        if o.virtual_constraints:
            out["alpha"][d] = lay.get(xv, f"{d}_alpha")
    cost = {"tracking": terms[0], "torso": terms[1], "torque": terms[2], "total": run.f}
    if o.weight_jerk > 0.0:
        cost["jerk"] = terms[3]
    return Solution(
        status=run.status, success=run.success,
        iterations=sum(int(st["iterations"]) for st in stages), solve_time_s=solve_time, build_time_s=build,
        cost_terms=cost, residuals=residuals, times=out["t"], q=out["q"], qd=out["v"], qdd=out["a"],
        u=out["u"], wrench=out["lam"], impulse=out["imp"], post_impact_qd=out["vplus"],
        alpha=out["alpha"], stages=stages)


def impact_map(dyn: BipedDynamics, q: FloatArray, qd_minus: FloatArray, side: str,
               rows: slice = slice(0, 3)) -> tuple[FloatArray, FloatArray]:
    """Plastic impact of ``side``'s foot: ``[D -J^T; J 0] [qd+; F] = [D qd-; 0]``, J the contact
    rows ``rows`` of the new stance foot (default x, z, pitch: the flat foot at rest afterwards;
    ``slice(0, 2)`` is a point foot). Returns (qd+, impulse in N s (and N m s))."""
    d = np.array(dyn.mass_matrix(q))
    j = np.array(dyn.contact[side](q, qd_minus)[1])[rows]
    k = j.shape[0]
    kkt = np.zeros((NQ + k, NQ + k))
    kkt[:NQ, :NQ] = d
    kkt[:NQ, NQ:] = -j.T
    kkt[NQ:, :NQ] = j
    rhs = np.concatenate([d @ qd_minus, np.zeros(k)])
    sol = np.linalg.solve(kkt, rhs)
    return sol[:NQ], sol[NQ:]
