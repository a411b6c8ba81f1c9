"""Four-domain heel-toe (multi-contact) gait of the amputee-prosthesis biped (issue 15 items 1+2).

Domains in cycle order, the prosthesis heel strike at t = 0 (docs/decisions/gaitopt.md,
"Multi-contact"):

- ``ph`` loading response, double support: the prosthesis rolls on its **heel** (point contact,
  the heel rocker) while the human foot rolls on its **toe** (pre-swing). It ends when the
  prosthesis toe reaches the ground (foot flat: an impact into the flat-foot contact) and, at the
  same instant, the human toe's normal force reaches zero (toe-off: a guard, no impact).
- ``ps`` prosthesis flat foot, human foot swinging; ends at the human **heel** strike (impact).
- ``pt`` pre-swing, double support: the prosthesis on its **toe**, the human on its heel; ends at
  the human foot flat (impact) with the prosthesis toe's normal force at zero (toe-off guard).
- ``hs`` human flat foot, prosthesis swinging; ends at the prosthesis heel strike (impact) into
  ``ph`` one stride on.

The human side is the mirror image, so the cycle is symmetric and periodic through all four
impacts. Both double supports last ``(stance_fraction - 1/2)`` of the stride (the normative
data's 60 % stance: 10 % each), the single supports the rest of the subject's step time.
Transcription, bounds and cost as the two-domain problem (:mod:`framework.gaitopt.nlp`); the
prosthesis curves are fitted afterwards with invariant ends: one stance curve over the hip position
through the three stance sub-domains (the committed files), or with ``stance_pieces`` one Bezier
piece per stance sub-domain (breaks at the foot flat and the human heel strike, continuous in value,
each piece's end velocities the optimum's on that side of the impact: the *_exact_multicontact
files, not adopted: docs/decisions/gaitopt.md "exact stance curves"); the hip over the prosthesis
sole point kept increasing through them; ``virtual_constraints`` makes one curve per domain NLP variables instead (tried once, did not
converge). :func:`refit_report` rewrites a committed file's curves from its stored optimum. The start is the normative guess or a stored report (``--warm-start``).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from framework.gait import PiecewiseBezier, bernstein_basis, bernstein_derivative_rows
from framework.gaitfit import NORMATIVE_STANCE_FRACTION, subject_thigh_scale, thigh_angle
from framework.gaitopt.body import COORDINATES, IDX, NQ
from framework.gaitopt.dynamics import SIDES, BipedDynamics, actuation_matrix
from framework.gaitopt.nlp import (
    NU,
    GaitOptOptions,
    Problem,
    Solution,
    _bounds,
    _Constraints,
    _ipopt,
    _Layout,
    _solver,
    fit_bezier,
    make_problem,
    put_domain_start,
    put_state_bounds,
    stored_solution,
    tracked,
)
from framework.normative import normative_angle
from framework.signals import FloatArray

if TYPE_CHECKING:
    from framework.gaitopt.command import OptimizeResult

MC_DOMAINS: tuple[str, ...] = ("ph", "ps", "pt", "hs")
#: Contacts of each domain: (side, kind); kind "flat" (x, z, pitch of the sole point: wrench
#: fx, fz, my) or a point "heel" / "toe" (x, z: fx, fz).
CONTACTS: dict[str, tuple[tuple[str, str], ...]] = {
    "ph": (("prosthesis", "heel"), ("human", "toe")),
    "ps": (("prosthesis", "flat"),),
    "pt": (("prosthesis", "toe"), ("human", "heel")),
    "hs": (("human", "flat"),),
}
NEXT = {"ph": "ps", "ps": "pt", "pt": "hs", "hs": "ph"}
#: The point that touches down at the end of each domain (its impact) and the toe that leaves by
#: the guard (normal force zero) at the same instant, if any.
STRIKE = {"ph": ("prosthesis", "toe"), "ps": ("human", "heel"), "pt": ("human", "toe"), "hs": ("prosthesis", "heel")}
TOE_OFF = {"ph": ("human", "toe"), "pt": ("prosthesis", "toe")}
PROSTHESIS_STANCE: tuple[str, ...] = ("ph", "ps", "pt")
#: Gait-file domain of each optimiser domain (stance is one curve through ph, ps, pt).
GAIT_DOMAIN = {"ph": "stance", "ps": "stance", "pt": "stance", "hs": "non_stance"}


def rows(kind: str) -> int:
    return 3 if kind == "flat" else 2


def points_of(contact: tuple[str, str]) -> tuple[tuple[str, str], ...]:
    """The foot points a contact holds on the ground (a flat foot holds heel and toe)."""
    side, kind = contact
    return ((side, "heel"), (side, "toe")) if kind == "flat" else (contact,)


def contact_functions(dyn: BipedDynamics) -> dict[tuple[str, str], ca.Function]:
    """(side, kind) -> Function q, qd -> (h, J, Jdot qd): the flat foot as the two-domain
    problem's, the heel and toe points from the tree's frames (world x, z)."""
    q = ca.SX.sym("q", NQ)
    qd = ca.SX.sym("qd", NQ)
    pts = dyn.points(q)
    names = dyn.frame_names
    out: dict[tuple[str, str], ca.Function] = {}
    for side in SIDES:
        out[(side, "flat")] = dyn.contact[side]
        for kind in ("heel", "toe"):
            p = pts[:, names.index(f"{side}_{kind}")]
            j = ca.jacobian(p, q)
            jd = ca.jacobian(j @ qd, q) @ qd
            out[(side, kind)] = ca.Function(f"contact_{side}_{kind}", [q, qd], [p, j, jd],
                                            ["q", "qd"], ["h", "J", "Jdot_qd"])
    return out


def stacked(funs: dict[tuple[str, str], ca.Function], contacts: tuple[tuple[str, str], ...],
            q: Any, qd: Any) -> tuple[Any, Any, Any]:
    """(h, J, Jdot qd) of a set of contacts, rows in the order of ``contacts``."""
    parts = [funs[c](q, qd) for c in contacts]
    return (ca.vertcat(*[p[0] for p in parts]), ca.vertcat(*[p[1] for p in parts]),
            ca.vertcat(*[p[2] for p in parts]))


def impact_map_contacts(dyn: BipedDynamics, q: FloatArray, qd_minus: FloatArray,
                        contacts: tuple[tuple[str, str], ...]) -> tuple[FloatArray, FloatArray]:
    """Plastic impact into ``contacts``: ``[D -J^T; J 0] [qd+; F] = [D qd-; 0]``."""
    funs = contact_functions(dyn)
    d = np.array(dyn.mass_matrix(q))
    j = np.array(ca.evalf(stacked(funs, contacts, ca.DM(q), ca.DM(qd_minus))[1]))
    k = j.shape[0]
    kkt = np.zeros((NQ + k, NQ + k))
    kkt[:NQ, :NQ] = d
    kkt[:NQ, NQ:] = -j.T
    kkt[NQ:, :NQ] = j
    sol = np.linalg.solve(kkt, np.concatenate([d @ qd_minus, np.zeros(k)]))
    return sol[:NQ], sol[NQ:]


# --------------------------------------------------------------------------- timing and targets

def double_support_s(problem: Problem) -> float:
    """Each double support: (stance fraction - 1/2) of the stride (NORMATIVE_STANCE_FRACTION)."""
    return (NORMATIVE_STANCE_FRACTION - 0.5) * 2.0 * problem.step_time_s


def durations(problem: Problem) -> dict[str, float]:
    ds = double_support_s(problem)
    ss = problem.step_time_s - ds
    return {"ph": ds, "ps": ss, "pt": ds, "hs": ss}


def starts(problem: Problem) -> dict[str, float]:
    dur = durations(problem)
    t, out = 0.0, {}
    for d in MC_DOMAINS:
        out[d] = t
        t += dur[d]
    return out


def intervals(options: GaitOptOptions) -> dict[str, int]:
    return {"ph": options.double_support_intervals, "ps": options.intervals,
            "pt": options.double_support_intervals, "hs": options.intervals}


def mc_targets(problem: Problem, t: FloatArray) -> FloatArray:
    """Normative angles at the cycle fraction of each leg (the prosthesis' cycle starts at its
    heel strike, the human's half a stride later): rows as :func:`nlp.targets`."""
    stride_t = 2.0 * problem.step_time_s
    s_p = np.mod(t / stride_t, 1.0)
    s_h = np.mod(s_p + 0.5, 1.0)
    scale = subject_thigh_scale(problem.subject, problem.device, NORMATIVE_STANCE_FRACTION)
    out = np.zeros((7, len(t)))
    out[1] = thigh_angle(s_h, scale)
    out[2] = normative_angle("knee", s_h)
    out[3] = normative_angle("ankle", s_h)
    out[4] = thigh_angle(s_p, scale)
    out[5] = normative_angle("knee", s_p)
    out[6] = normative_angle("ankle", s_p)
    return out


def point_times(problem: Problem) -> dict[str, FloatArray]:
    dur, st, n = durations(problem), starts(problem), intervals(problem.options)
    return {d: st[d] + np.linspace(0.0, dur[d], 2 * n[d] + 1) for d in MC_DOMAINS}


# --------------------------------------------------------------------------- the NLP

def build_mc_nlp(problem: Problem) -> tuple[dict[str, Any], dict[str, Any], _Layout, _Constraints]:
    o = problem.options
    dyn = problem.dyn
    wn = problem.weight_n
    u_max = problem.torque_limits()
    b = actuation_matrix()
    mu = problem.friction
    tree = problem.segments.tree
    funs = contact_functions(dyn)
    nint = intervals(o)
    dur = durations(problem)
    times = point_times(problem)
    stride_time = 2.0 * problem.step_time_s
    frame_index = {name: i for i, name in enumerate(dyn.frame_names)}
    nf = len(dyn.frame_names)

    lay = _Layout()
    for d in MC_DOMAINS:
        p = 2 * nint[d] + 1
        m = sum(rows(k) for _, k in CONTACTS[d])
        for name, r in (("q", NQ), ("v", NQ), ("a", NQ), ("u", NU), ("lam", m)):
            lay.add(f"{d}_{name}", r, p)
    deg = o.bezier_degree
    if o.virtual_constraints:
        lay.add("stance_alpha", 2, deg + 1)   # one curve through ph, ps, pt
        lay.add("hs_alpha", 2, deg + 1)
    for d in MC_DOMAINS:  # impact at the end of d into NEXT[d]
        lay.add(f"{d}_vplus", NQ, 1)
        lay.add(f"{d}_impulse", sum(rows(k) for _, k in CONTACTS[NEXT[d]]), 1)
    x = ca.MX.sym("x", lay.size)
    g = _Constraints()

    q_s, v_s, a_s, u_s = (ca.SX.sym(s, NQ if s != "u" else NU) for s in ("q", "v", "a", "u"))
    mass_m = dyn.mass_matrix(q_s)
    bias = dyn.bias(q_s, v_s)
    xi = ca.SX.sym("xi", NQ)
    cost_track: Any = 0.0
    cost_torso: Any = 0.0
    cost_torque: Any = 0.0
    w_joint = np.array([o.weight_torso, 1, 1, 1, 1, 1, 1], dtype=float)
    w_joint[1:] *= o.weight_tracking
    sole_p = funs[("prosthesis", "flat")]
    joints = [IDX["prosthesis_knee"], IDX["prosthesis_ankle"]]
    if o.virtual_constraints:
        ts = ca.SX.sym("tau")
        bern = ca.Function("bern", [ts], [ca.vertcat(*[math.comb(deg, k) * ts**k * (1 - ts) ** (deg - k)
                                                       for k in range(deg + 1)])])
        # dB/dtau = deg * sum (alpha_{k+1} - alpha_k) b_{k, deg-1}: as weights on alpha
        dbern = ca.Function("dbern", [ts], [ca.jacobian(bern(ts), ts)])
        hx_fun = ca.Function("hx", [q_s], [q_s[0] - sole_p(q_s, ca.DM.zeros(NQ))[0][0]])
        hxd_fun = ca.Function("hxd", [q_s, v_s], [v_s[0] - (sole_p(q_s, v_s)[1] @ v_s)[0]])
        hx_start = hx_fun(lay.view(x, "ph_q")[:, 0])
        hx_span = hx_fun(lay.view(x, "pt_q")[:, -1]) - hx_start
    for d in MC_DOMAINS:
        n = nint[d]
        pts = 2 * n + 1
        h = dur[d] / n
        contacts = CONTACTS[d]
        m = sum(rows(k) for _, k in contacts)
        l_s = ca.SX.sym("l", m)
        hc, jc, jdqd = stacked(funs, contacts, q_s, v_s)
        res = (mass_m @ a_s + bias - b @ (u_max * u_s) - jc.T @ (wn * l_s)) / wn
        dyn_fun = ca.Function(f"dyn_{d}", [q_s, v_s, a_s, u_s, l_s], [res]).map(pts)
        hol_fun = ca.Function(f"hol_{d}", [q_s], [ca.substitute(hc, v_s, ca.DM.zeros(NQ))]).map(pts)
        vel_fun = ca.Function(f"vel_{d}", [q_s, v_s], [jc @ v_s]).map(pts)
        acc_fun = ca.Function(f"acc_{d}", [q_s, v_s, a_s], [jc @ a_s + jdqd])
        q, v, a = lay.view(x, f"{d}_q"), lay.view(x, f"{d}_v"), lay.view(x, f"{d}_a")
        u, lam = lay.view(x, f"{d}_u"), lay.view(x, f"{d}_lam")
        g.add("dynamics", dyn_fun(q, v, a, u, lam))
        # Holonomic contacts as the two-domain problem: position and velocity on the knots,
        # acceleration on the first point (docs/decisions/gaitopt.md).
        hq = hol_fun(q)[:, 0::2]
        g.add("contact", hq[:, 1:] - ca.repmat(hq[:, 0], 1, n))
        g.add("contact", vel_fun(q, v)[:, 2::2])
        g.add("contact", acc_fun(q[:, 0], v[:, 0], a[:, 0]))
        k0, k1, km = slice(0, pts - 1, 2), slice(2, pts, 2), slice(1, pts, 2)
        g.add("collocation", q[:, km] - (q[:, k0] + q[:, k1]) / 2 - h / 8 * (v[:, k0] - v[:, k1]))
        g.add("collocation", v[:, km] - (v[:, k0] + v[:, k1]) / 2 - h / 8 * (a[:, k0] - a[:, k1]))
        g.add("collocation", q[:, k1] - q[:, k0] - h / 6 * (v[:, k0] + 4 * v[:, km] + v[:, k1]))
        g.add("collocation", v[:, k1] - v[:, k0] - h / 6 * (a[:, k0] + 4 * a[:, km] + a[:, k1]))
        # Wrenches: unilateral, friction cone, flat foot's centre of pressure on the sole.
        r = 0
        for side, kind in contacts:
            fx, fz = lam[r, :], lam[r + 1, :]
            if TOE_OFF.get(d) == (side, kind):
                # The guard: the leaving toe ends unloaded (fx = fz = 0: the cone's two rows
                # would both be active there, a degenerate pair).
                g.add("toe_off", lam[r:r + 2, -1])
                fx, fz = fx[:-1], fz[:-1]
            g.add("unilateral", fz, 0.0, np.inf)
            g.add("friction", ca.vertcat(mu * fz - fx, mu * fz + fx), 0.0, np.inf)
            if kind == "flat":
                my = lam[r + 2, :]
                g.add("cop", ca.vertcat(-my - tree.foot_heel_x[side] * fz, tree.foot_toe_x[side] * fz + my),
                      0.0, np.inf)
            r += rows(kind)
        # Every foot point off the ground is above it; a swinging foot clears the parabola.
        held = {p for c in contacts for p in points_of(c)}
        ps_all = dyn.points.map(pts)(q)
        tau = np.linspace(0.0, 1.0, pts)
        lift = 4.0 * o.clearance_m * tau * (1.0 - tau)
        for side in SIDES:
            swinging = not any(s == side for s, _ in contacts)
            for kind in ("heel", "toe"):
                if (side, kind) in held:
                    continue
                z = ps_all[1, ca.Slice(frame_index[f"{side}_{kind}"], nf * pts, nf)]
                g.add("ground", z, 0.0, np.inf)
                if swinging:
                    g.add("clearance", z[1:-1] - lift[1:-1].reshape(1, -1), 0.0, np.inf)
        g.add("phase", v[0, :], o.min_hip_speed_m_s, np.inf)
        if d in PROSTHESIS_STANCE:
            # the gait file's stance phase (hip over the prosthesis sole point) increases
            sv = ca.Function("sole_v", [q_s, v_s], [(sole_p(q_s, v_s)[1] @ v_s)[0]]).map(pts)(q, v)
            g.add("phase", v[0, :] - sv, o.min_hip_speed_m_s, np.inf)
        # The event ending the domain: the striking point on the ground and arriving; a toe
        # leaving by the guard has no normal force left.
        side, kind = STRIKE[d]
        hs_end, js_end, _ = funs[(side, kind)](q[:, -1], v[:, -1])
        g.add("strike", hs_end[1])
        g.add("strike", (js_end @ v[:, -1])[1], -np.inf, 0.0)
        # Impact into the next domain's contacts; released points separate.
        nxt = CONTACTS[NEXT[d]]
        vplus, imp = lay.view(x, f"{d}_vplus"), lay.view(x, f"{d}_impulse")
        _, jn, _ = stacked(funs, nxt, q[:, -1], v[:, -1])
        g.add("impact", (dyn.mass_matrix(q[:, -1]) @ (vplus - v[:, -1]) - jn.T @ (wn * imp)) / wn)
        g.add("impact", jn @ vplus)
        r = 0
        for _, kind in nxt:
            g.add("impact_impulse", ca.vertcat(imp[r + 1], mu * imp[r + 1] - imp[r], mu * imp[r + 1] + imp[r]),
                  0.0, np.inf)
            r += rows(kind)
        released = held - {p for c in nxt for p in points_of(c)}
        pv = dyn.point_velocities(q[:, -1], vplus)
        for side, kind in sorted(released):
            g.add("liftoff", pv[1, frame_index[f"{side}_{kind}"]], 0.0, np.inf)
        if o.virtual_constraints:
            # HZD outputs: the prosthesis joints ARE the curves on every point; their rates at
            # both ends of every domain are the curve's (through the impacts inside the stance).
            if d in PROSTHESIS_STANCE:
                alpha = lay.view(x, "stance_alpha")
                tau_d = (hx_fun.map(pts)(q) - hx_start) / hx_span
                rate = [hxd_fun(q[:, i], v[:, i]) / hx_span for i in (0, -1)]
            else:
                alpha = lay.view(x, "hs_alpha")
                tau_d = ca.DM(np.linspace(0.0, 1.0, pts)).T
                rate = [ca.DM(1.0 / dur[d])] * 2
            y = q[joints, :] - alpha @ bern.map(pts)(tau_d)
            # ps and pt start at the previous stance domain's last q (continuity) on the same
            # curve: their first output rows would repeat those (a rank-deficient Jacobian)
            g.add("outputs", y[:, 1:] if d in ("ps", "pt") else y)
            for k, i in enumerate((0, -1)):
                g.add("output_ends", v[joints, i] - (alpha @ dbern(tau_d[i])) * rate[k])
        # Costs (stride means, Simpson weights on the half-interval grid).
        simpson = np.ones(pts)
        simpson[1:-1:2] = 4.0
        simpson[2:-1:2] = 2.0
        simpson *= (h / 2.0) / 3.0
        wt = ca.DM(simpson / stride_time)
        track = ca.Function("track", [xi], [tracked(xi)]).map(pts)
        err = track(q) - ca.DM(mc_targets(problem, times[d]))
        cost_track += ca.sum1(ca.DM(w_joint[1:]) * ca.sum2((err[1:, :] ** 2) * ca.repmat(wt.T, 6, 1)))
        cost_torso += w_joint[0] * ca.sum2((err[0, :] ** 2) * wt.T)
        cost_torque += o.weight_torque * ca.sum1(ca.sum2((u**2) * ca.repmat(wt.T, NU, 1)))
    # Continuity through the impacts; periodicity one stride on.
    shift = np.zeros(NQ)
    shift[0] = problem.stride_m
    for d in MC_DOMAINS:
        nd = NEXT[d]
        q_end = lay.view(x, f"{d}_q")[:, -1]
        q_next = lay.view(x, f"{nd}_q")[:, 0]
        group = "periodicity" if nd == "ph" else "continuity"
        g.add(group, q_next - (q_end - shift if nd == "ph" else q_end))
        g.add(group, lay.view(x, f"{nd}_v")[:, 0] - lay.view(x, f"{d}_vplus"))
    # The prosthesis heel strikes where the two-domain problem's flat foot has its heel.
    heel0 = funs[("prosthesis", "heel")](lay.view(x, "ph_q")[:, 0], ca.DM.zeros(NQ))[0]
    # Only x: its height is the strike row at the end of hs (periodicity carries it over), and
    # a second row for it would make the constraint Jacobian rank deficient.
    g.add("contact", heel0[0] - problem.device.foot.heel_x_m)
    total = cost_track + cost_torso + cost_torque
    nlp = {"x": x, "f": total, "g": ca.vertcat(*g.exprs)}
    terms = ca.Function("terms", [x], [cost_track, cost_torso, cost_torque])
    lbx, ubx = _mc_box(problem, lay)
    extra = {"lbx": lbx, "ubx": ubx, "lbg": np.concatenate(g.lower), "ubg": np.concatenate(g.upper),
             "terms": terms}
    return nlp, extra, lay, g


def _wrench_bounds(contacts: tuple[tuple[str, str], ...], fz_max: float) -> tuple[FloatArray, FloatArray]:
    """Box on (fx, fz[, my]) per contact in body weights (impulses in body weight seconds)."""
    lo: list[float] = []
    hi: list[float] = []
    for _, kind in contacts:
        lo += [-fz_max / 2.0, 0.0] + ([-1.0] if kind == "flat" else [])
        hi += [fz_max / 2.0, fz_max] + ([1.0] if kind == "flat" else [])
    return np.array(lo), np.array(hi)


def _mc_box(problem: Problem, lay: _Layout) -> tuple[FloatArray, FloatArray]:
    lo = np.full(lay.size, -np.inf)
    hi = np.full(lay.size, np.inf)
    qb, vb, ab = _bounds(problem)
    nint = intervals(problem.options)
    for d in MC_DOMAINS:
        pts = 2 * nint[d] + 1
        put_state_bounds(lay, lo, hi, d, pts, (qb, vb, ab))
        wl, wh = _wrench_bounds(CONTACTS[d], 4.0)
        lay.put(lo, f"{d}_lam", np.repeat(wl[:, None], pts, 1))
        lay.put(hi, f"{d}_lam", np.repeat(wh[:, None], pts, 1))
        lay.put(lo, f"{d}_vplus", -vb)
        lay.put(hi, f"{d}_vplus", vb)
        il, ih = _wrench_bounds(CONTACTS[NEXT[d]], 1.0)
        lay.put(lo, f"{d}_impulse", il)
        lay.put(hi, f"{d}_impulse", ih)
    return lo, hi


# --------------------------------------------------------------------------- initial point

#: The contact each domain's normative guess puts on the ground (at `place` in normative_guess).
_GUESS_ANCHOR = {"ph": ("prosthesis", "heel"), "ps": ("prosthesis", "flat"), "pt": ("prosthesis", "toe"),
                 "hs": ("human", "flat")}


def normative_guess(problem: Problem, lay: _Layout) -> FloatArray:
    """The data's angles at each point's cycle fraction, torso upright, the domain's anchor
    contact on the ground where the cycle puts it (a flat foot made flat by its ankle), the
    other foot wherever the angles leave it; velocities and accelerations by finite differences,
    no torque, body weight shared by the contacts. The kinematic guess of the two-domain
    problem, per domain; IPOPT fixes the rest."""
    funs = contact_functions(problem.dyn)
    times = point_times(problem)
    dev = problem.device.foot
    place = {"ph": dev.heel_x_m, "ps": 0.0, "pt": dev.toe_x_m, "hs": 0.5 * problem.stride_m}
    lo, hi = _bounds(problem)[0]
    x0 = np.zeros(lay.size)
    for d in MC_DOMAINS:
        t = times[d]
        tg = mc_targets(problem, t)
        q = np.zeros((NQ, len(t)))
        for row, name in enumerate(("human_hip", "human_knee", "human_ankle", "residual_hip",
                                    "prosthesis_knee", "prosthesis_ankle"), start=1):
            q[IDX[name]] = tg[row]
        side, kind = _GUESS_ANCHOR[d]
        if kind == "flat":
            hip, knee, ankle = (IDX["residual_hip" if side == "prosthesis" else "human_hip"],
                                IDX[f"{side}_knee"], IDX[f"{side}_ankle"])
            q[ankle] = np.clip(-q[hip] + q[knee], lo[ankle] + 1e-3, hi[ankle] - 1e-3)  # foot pitch 0
        q[3:] = np.clip(q[3:], lo[3:, None] + 1e-3, hi[3:, None] - 1e-3)
        for i in range(len(t)):
            h = np.array(funs[(side, kind)](q[:, i], np.zeros(NQ))[0]).ravel()
            q[0, i] += place[d] - h[0]
            q[1, i] -= h[1]
        v = np.asarray(np.gradient(q, t, axis=1))
        a = np.asarray(np.gradient(v, t, axis=1))
        lay.put(x0, f"{d}_q", q)
        lay.put(x0, f"{d}_v", np.clip(v, -4.0, 4.0))
        lay.put(x0, f"{d}_a", np.clip(a, -100.0, 100.0))
        share = 1.0 / len(CONTACTS[d])
        lay.put(x0, f"{d}_lam", np.repeat(np.concatenate([[0.0, share] + ([0.0] if k == "flat" else [])
                                                          for _, k in CONTACTS[d]])[:, None], len(t), 1))
        lay.put(x0, f"{d}_vplus", np.clip(v[:, -1], -4.0, 4.0))
    return x0


def warm_from_two_domain(problem: Problem, lay: _Layout, base: Solution) -> FloatArray:
    """A two-domain optimum (ps then hs, the prosthesis strike at t = 0) resampled in time onto
    the four domains: q, qd, qdd and torques interpolated in the two-domain domain that covers
    each instant, the stance wrench on the contact of the same foot (heel or toe: its force;
    the other foot's contact starts unloaded). IPOPT restores the contacts the two-domain gait
    does not have (the prosthesis toe in ``pt``, the human toe in ``ph``)."""
    x0 = np.zeros(lay.size)
    u_max = problem.torque_limits()
    wn = problem.weight_n
    t_step = problem.step_time_s
    times = point_times(problem)
    src = {"ps": (0.0, base.q["ps"].shape[1]), "hs": (t_step, base.q["hs"].shape[1])}

    def sample(key: str, t: FloatArray, field: dict[str, FloatArray]) -> FloatArray:
        t0, n = src[key]
        grid = t0 + np.linspace(0.0, t_step, n)
        arr = field[key]
        return np.array([np.interp(t, grid, arr[i]) for i in range(arr.shape[0])])

    for d in MC_DOMAINS:
        t = times[d]
        key = "ps" if d in ("ph", "ps") else "hs"
        q = sample(key, t, base.q)
        lay.put(x0, f"{d}_q", q)
        lay.put(x0, f"{d}_v", sample(key, t, base.qd))
        lay.put(x0, f"{d}_a", sample(key, t, base.qdd))
        lay.put(x0, f"{d}_u", np.clip(sample(key, t, base.u) / u_max[:, None], -1.0, 1.0))
        w = sample(key, t, base.wrench) / wn
        lam = []
        stance_side = "prosthesis" if key == "ps" else "human"
        for side, kind in CONTACTS[d]:
            if side == stance_side:
                lam.append(w if kind == "flat" else w[:2])
            else:
                lam.append(np.zeros((rows(kind), len(t))))
        lay.put(x0, f"{d}_lam", np.vstack(lam))
        nd = NEXT[d]
        nkey = "ps" if nd in ("ph", "ps") else "hs"
        lay.put(x0, f"{d}_vplus", sample(nkey, times[nd][:1], base.qd).ravel())
    return x0


# --------------------------------------------------------------------------- solve

def warm_from_multicontact(problem: Problem, lay: _Layout, base: Solution) -> FloatArray:
    """A stored four-domain optimum (same layout) as the start, the curves' coefficients by the
    invariant-ends fit of :func:`build_mc_outputs` (virtual constraints from the post-hoc optimum)."""
    x0 = np.zeros(lay.size)
    for d in MC_DOMAINS:
        put_domain_start(problem, lay, x0, d, base)
    if problem.options.virtual_constraints:
        alphas = fitted_curves(problem, base)[0]
        lay.put(x0, "stance_alpha", alphas["stance"])
        lay.put(x0, "hs_alpha", alphas["non_stance"])
    return x0


def solve_multicontact(problem: Problem, warm: Solution | None, print_level: int = 0) -> Solution:
    """From ``warm``: a two-domain optimum (resampled in time) or a four-domain one (``ph`` in
    its ``q``: used as it is); None: the normative guess."""
    t0 = time.perf_counter()
    o = problem.options
    nlp, extra, lay, g = build_mc_nlp(problem)
    if warm is None:
        x0 = normative_guess(problem, lay)
    else:
        x0 = (warm_from_multicontact if "ph" in warm.q else warm_from_two_domain)(problem, lay, warm)
    solver = _solver(nlp, o, print_level, max(o.max_cpu_s - (time.perf_counter() - t0), 1.0))
    build = time.perf_counter() - t0
    run = _ipopt(solver, extra, x0, None, extra["lbg"], extra["ubg"])
    viol = np.maximum(np.maximum(extra["lbg"] - run.g, run.g - extra["ubg"]), 0.0)
    residuals: dict[str, float] = {}
    for group, start, size in g.groups:
        residuals[group] = max(residuals.get(group, 0.0), float(viol[start:start + size].max(initial=0.0)))
    residuals["bounds"] = float(np.maximum(np.maximum(extra["lbx"] - run.x, run.x - extra["ubx"]), 0.0).max())
    terms = [float(v) for v in extra["terms"](run.x)]
    u_max = problem.torque_limits()
    wn = problem.weight_n
    times = point_times(problem)
    get = lay.get
    xv = run.x
    return Solution(
        status=run.status, success=run.success, iterations=run.iterations, solve_time_s=run.time_s,
        build_time_s=build,
        cost_terms={"tracking": terms[0], "torso": terms[1], "torque": terms[2], "total": run.f},
        residuals=residuals, times=times,
        q={d: get(xv, f"{d}_q") for d in MC_DOMAINS}, qd={d: get(xv, f"{d}_v") for d in MC_DOMAINS},
        qdd={d: get(xv, f"{d}_a") for d in MC_DOMAINS},
        u={d: get(xv, f"{d}_u") * u_max[:, None] for d in MC_DOMAINS},
        wrench={d: get(xv, f"{d}_lam") * wn for d in MC_DOMAINS},
        impulse={d: get(xv, f"{d}_impulse").ravel() * wn for d in MC_DOMAINS},
        post_impact_qd={d: get(xv, f"{d}_vplus").ravel() for d in MC_DOMAINS},
        alpha=({"stance": get(xv, "stance_alpha"), "non_stance": get(xv, "hs_alpha")}
               if o.virtual_constraints else {}),
        stages=[{"stage": "multicontact", "status": run.status, "iterations": run.iterations,
                 "time_s": run.time_s, "cost": terms[0] + terms[1] + terms[2]}])


# --------------------------------------------------------------------------- outputs

def stance_phase(problem: Problem, sol: Solution) -> tuple[FloatArray, FloatArray, float, float]:
    """(hip over prosthesis sole x, its rate) on the concatenated stance points (ph, ps, pt),
    and the start and end values (the gait file's stance_x_start_m / end)."""
    xs, rs = [], []
    for d in PROSTHESIS_STANCE:
        q, v = sol.q[d], sol.qd[d]
        for i in range(q.shape[1]):
            h, j, _ = problem.dyn.contact["prosthesis"](q[:, i], v[:, i])
            xs.append(q[0, i] - float(h[0]))
            rs.append(v[0, i] - float((np.array(j) @ v[:, i])[0]))
    x = np.array(xs)
    return x, np.array(rs), float(x[0]), float(x[-1])


def fitted_curves(problem: Problem, sol: Solution) -> tuple[dict[str, FloatArray], FloatArray, float, float]:
    """Invariant-ends least-squares curves (2 x (degree + 1) per gait-file domain) of a
    four-domain trajectory, the stance tau of its ph, ps, pt points and the phase range."""
    deg = problem.options.bezier_degree
    dur = durations(problem)
    x, rate, x0, x1 = stance_phase(problem, sol)
    span = x1 - x0
    tau_st = (x - x0) / span
    q_st = np.hstack([sol.q[d] for d in PROSTHESIS_STANCE])
    v_first, v_last = sol.qd["ph"][:, 0], sol.qd["pt"][:, -1]
    tau_hs = np.linspace(0.0, 1.0, sol.q["hs"].shape[1])
    out: dict[str, list[FloatArray]] = {"stance": [], "non_stance": []}
    for joint in ("knee", "ankle"):
        i = IDX[f"prosthesis_{joint}"]
        out["stance"].append(fit_bezier(tau_st, q_st[i], deg, float(rate[0] / span), float(rate[-1] / span),
                                        float(v_first[i]), float(v_last[i])))
        out["non_stance"].append(fit_bezier(tau_hs, sol.q["hs"][i], deg, 1.0 / dur["hs"], 1.0 / dur["hs"],
                                            float(sol.qd["hs"][i, 0]), float(sol.qd["hs"][i, -1])))
    return {k: np.array(v) for k, v in out.items()}, tau_st, x0, x1


def fit_bezier_ends(s: FloatArray, y: FloatArray, degree: int, rate0: float, rate1: float,
                    y0: float, y1: float, yd0: float, yd1: float,
                    pinned: tuple[tuple[float, float], ...] = ()) -> FloatArray:
    """Least-squares Bezier of ``y(s)`` on [0, 1] with given end values ``y0, y1`` and end
    velocities ``yd0, yd1`` (``dB/ds * ds/dt``): :func:`nlp.fit_bezier` with the end values
    passed in, so two pieces meeting at a break share one value exactly. ``pinned``: more
    (s, value) equalities, if any."""
    a = bernstein_basis(degree, s)
    v0, v1, d0, d1 = bernstein_derivative_rows(degree)
    rows = [v0, v1, rate0 * d0, rate1 * d1]
    d = [y0, y1, yd0, yd1]
    for s_k, y_k in pinned:
        rows.append(bernstein_basis(degree, np.array([s_k]))[0])
        d.append(y_k)
    c = np.vstack(rows)
    n = degree + 1
    m = c.shape[0]
    kkt = np.zeros((n + m, n + m))
    kkt[:n, :n] = 2.0 * a.T @ a
    kkt[:n, n:] = c.T
    kkt[n:, :n] = c
    rhs = np.concatenate([2.0 * a.T @ y, np.array(d)])
    return np.asarray(np.linalg.solve(kkt, rhs)[:n])


def piecewise_stance(problem: Problem, sol: Solution) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, float]]]:
    """Per joint the stance as one Bezier piece per sub-domain (ph, ps, pt) fitted to the
    optimum with invariant ends (gait-file ``{breaks, pieces}``), and each joint's fit error
    over the stance points (every point scored by its own sub-domain's piece)."""
    deg = problem.options.bezier_degree
    x, rate, x0, x1 = stance_phase(problem, sol)
    span = x1 - x0
    tau = (x - x0) / span
    sizes = [sol.q[d].shape[1] for d in PROSTHESIS_STANCE]
    cuts = np.cumsum([0, *sizes])
    edges = [0.0, float(tau[cuts[1] - 1]), float(tau[cuts[2] - 1]), 1.0]
    curves: dict[str, dict[str, Any]] = {}
    fit: dict[str, dict[str, float]] = {}
    for joint in ("knee", "ankle"):
        i = IDX[f"prosthesis_{joint}"]
        q = np.hstack([sol.q[d][i] for d in PROSTHESIS_STANCE])
        qd = np.hstack([sol.qd[d][i] for d in PROSTHESIS_STANCE])
        # the value at a break: the pre-impact point's (the post-impact one equals it to the
        # impact constraint's residual); shared by both pieces so the curve is continuous
        ends = [float(q[0]), float(q[cuts[1] - 1]), float(q[cuts[2] - 1]), float(q[-1])]
        pieces, errs = [], []
        for k in range(3):
            lo, hi = int(cuts[k]), int(cuts[k + 1])
            width = edges[k + 1] - edges[k]
            s_loc = np.clip((tau[lo:hi] - edges[k]) / width, 0.0, 1.0)
            r = rate[lo:hi] / span / width
            alpha = fit_bezier_ends(s_loc, q[lo:hi], deg, float(r[0]), float(r[-1]), ends[k], ends[k + 1],
                                    float(qd[lo]), float(qd[hi - 1]))
            alpha = np.round(alpha, 12)
            alpha[0], alpha[-1] = round(ends[k], 12), round(ends[k + 1], 12)
            pieces.append([float(c) for c in alpha])
            errs.append(bernstein_basis(deg, s_loc) @ alpha - q[lo:hi])
        err = np.concatenate(errs)
        curves[joint] = {"breaks": [round(edges[1], 12), round(edges[2], 12)], "pieces": pieces}
        PiecewiseBezier(curves[joint]["breaks"], pieces)  # continuity and breaks, before writing
        fit[joint] = {"rms_rad": float(np.sqrt(np.mean(err**2))), "max_rad": float(np.abs(err).max())}
    return curves, fit


def build_mc_outputs(problem: Problem, sol: Solution, inputs: Any, name: str, key: str,
                     wall_s: float, stance_pieces: bool = False) -> tuple[dict[str, Any], dict[str, Any]]:
    """Gait file and report of a four-domain solution. ``stance_pieces``: the stance as one
    piece per sub-domain (the exact files); the default is one stance curve over all three,
    the committed files' format (the exact curves were not adopted: docs/decisions/gaitopt.md,
    "exact stance curves")."""
    from framework.gaitopt.command import code_version

    o = problem.options
    deg = o.bezier_degree
    dur = durations(problem)
    alphas, tau_st, x0, x1 = fitted_curves(problem, sol)
    if sol.alpha:  # virtual constraints: the curves are the NLP's own
        alphas = {k: np.asarray(v) for k, v in sol.alpha.items()}
    q_st = np.hstack([sol.q[d] for d in PROSTHESIS_STANCE])
    tau_hs = np.linspace(0.0, 1.0, sol.q["hs"].shape[1])
    curves: dict[str, dict[str, list[float]]] = {"stance": {}, "non_stance": {}}
    fit: dict[str, dict[str, dict[str, float]]] = {"stance": {}, "non_stance": {}}
    for row, joint in enumerate(("knee", "ankle")):
        i = IDX[f"prosthesis_{joint}"]
        for key_d, tau, y in (("stance", tau_st, q_st[i]), ("non_stance", tau_hs, sol.q["hs"][i])):
            alpha = alphas[key_d][row]
            err = bernstein_basis(deg, tau) @ alpha - y
            curves[key_d][joint] = [round(float(c), 12) for c in alpha]
            fit[key_d][joint] = {"rms_rad": float(np.sqrt(np.mean(err**2))), "max_rad": float(np.abs(err).max())}
    fit_single = {k: dict(v) for k, v in fit["stance"].items()}
    stance_curves: dict[str, Any] = dict(curves["stance"])
    if stance_pieces and not sol.alpha:  # the fitted optimum: one piece per stance sub-domain
        stance_curves, fit["stance"] = piecewise_stance(problem, sol)
    n_ph, n_ps = sol.q["ph"].shape[1], sol.q["ps"].shape[1]
    boundaries = {"foot_flat": float(tau_st[n_ph - 1]), "human_heel_strike": float(tau_st[n_ph + n_ps - 1])}
    residual_max = max(sol.residuals.values())
    converged = sol.success and residual_max <= o.constraint_tol
    stance_s = dur["ph"] + dur["ps"] + dur["pt"]
    phase = {"variable": "hip_x", "stance_x_start_m": x0, "stance_x_end_m": x1,
             "hip_to_socket_m": problem.segments.residual_thigh_length_m,
             "stance_duration_s": stance_s, "non_stance_duration_s": dur["hs"]}
    gait = {
        "name": name,
        "description": (f"HZD gait optimisation, multi-contact (four domains: heel rocker with double "
                        f"support, flat foot, toe roll with double support, swing; {o.intervals} / "
                        f"{o.double_support_intervals} Hermite-Simpson intervals per single / double "
                        f"support), degree-{deg} Bezier "
                        + ("as virtual constraints (the curves are the optimum)" if o.virtual_constraints
                           else "fitted to the optimum with invariant ends" if not stance_pieces
                           else "fitted to the optimum with invariant ends (stance: one piece per "
                                "sub-domain, breaks at the foot flat and the human heel strike)")
                        + ", stance over the forward hip position"),
        "source": "prosthesis gait optimize --contact multicontact (framework/gaitopt; docs/decisions/gaitopt.md)",
        "subject": inputs.subject.name,
        "device": inputs.device.name,
        "phase": phase,
        "stance": stance_curves,
        "non_stance": curves["non_stance"],
    }
    # stance-foot drift and speed per contact
    funs = contact_functions(problem.dyn)
    drift = speed = 0.0
    for d in MC_DOMAINS:
        q, v = sol.q[d], sol.qd[d]
        h0 = np.array(ca.evalf(stacked(funs, CONTACTS[d], ca.DM(q[:, 0]), ca.DM(v[:, 0]))[0])).ravel()
        for i in range(q.shape[1]):
            h, j, _ = (np.array(ca.evalf(e)) for e in stacked(funs, CONTACTS[d], ca.DM(q[:, i]), ca.DM(v[:, i])))
            drift = max(drift, float(np.abs(h.ravel() - h0).max()))
            speed = max(speed, float(np.abs(j @ v[:, i]).max()))
    u_max = problem.torque_limits()
    report: dict[str, Any] = {
        "gait": name,
        "converged": converged,
        "contact_model": "multicontact",
        "subject": {"name": inputs.subject.name, "file": str(inputs.subject_path)},
        "device": {"name": inputs.device.name, "file": str(inputs.device_path)},
        "terrain": {"file": str(inputs.terrain_path), "friction": problem.friction},
        "options": o.model_dump(),
        "cache_key": key,
        "code_version": code_version(),
        "ipopt": {"status": sol.status, "success": sol.success, "iterations": sol.iterations,
                  "solve_time_s": sol.solve_time_s, "build_time_s": sol.build_time_s},
        "stages": sol.stages,
        "wall_time_s": wall_s,
        "residual_tolerance": o.constraint_tol,
        "residual_max": residual_max,
        "residuals": sol.residuals,
        "contact_drift_m": drift,
        "stance_foot_speed_max": speed,
        "cost_terms": sol.cost_terms,
        "bezier_fit": fit,
        "bezier_fit_single_stance_curve": fit_single,
        "phase": phase,
        "stance_sub_domains": {"tau_at": boundaries, "durations_s": dur,
                               "order": ["ph (heel rocker, human toe)", "ps (flat foot)",
                                         "pt (toe roll, human heel)"]},
        "walking": {"speed_m_s": inputs.subject.walking_speed_m_s, "step_time_s": problem.step_time_s,
                    "stride_length_m": problem.stride_m},
        "torque_limits_nm": dict(zip(COORDINATES[3:], u_max.tolist(), strict=True)),
        "peak_torques_nm": {d: dict(zip(COORDINATES[3:], np.abs(sol.u[d]).max(axis=1).tolist(), strict=True))
                            for d in MC_DOMAINS},
        "trajectory": {
            "description": ("every collocation point of the four domains (cycle order ph, ps, pt, hs; t = 0 at "
                            "the prosthesis heel strike); ground_wrench rows per contact in `contacts` order: "
                            "(fx, fz) for a heel or toe point, (fx, fz, my) for a flat foot at its sole point; "
                            "the impact at the end of each domain into the next one's contacts"),
            "coordinates": list(COORDINATES),
            "actuated": list(COORDINATES[3:]),
            "domains": {d: {"contacts": [list(c) for c in CONTACTS[d]], "t_s": sol.times[d].tolist(),
                            "q": sol.q[d].tolist(), "qd": sol.qd[d].tolist(), "qdd": sol.qdd[d].tolist(),
                            "torque_nm": sol.u[d].tolist(), "ground_wrench": sol.wrench[d].tolist()}
                        for d in MC_DOMAINS},
            "impacts": {d: {"into": NEXT[d], "strike": list(STRIKE[d]), "qd_plus": sol.post_impact_qd[d].tolist(),
                            "impulse": sol.impulse[d].tolist()} for d in MC_DOMAINS},
        },
    }
    return gait, report


def solution_from_mc_trajectory(traj: dict[str, Any], options: GaitOptOptions) -> Solution:
    """A stored four-domain trajectory (this layout: points per domain, coordinates) to start from."""
    if list(traj.get("coordinates", [])) != list(COORDINATES):
        raise ValueError(f"trajectory coordinates {traj.get('coordinates')} are not {list(COORDINATES)}")
    n = intervals(options)
    doms = traj["domains"]
    for d in MC_DOMAINS:
        if len(doms[d]["t_s"]) != 2 * n[d] + 1:
            raise ValueError(f"domain {d} has {len(doms[d]['t_s'])} points, this problem {2 * n[d] + 1}")
    return stored_solution(doms, traj["impacts"], MC_DOMAINS)


def optimize_multicontact(subject: str | Path, out: str | Path, device: str, options: GaitOptOptions,
                          cache_dir: Path | None, use_cache: bool, print_level: int,
                          warm_start: Path | None, stance_pieces: bool = False) -> OptimizeResult:
    """As :func:`command.optimize`, for the four-domain problem. The start: the normative guess,
    or a stored report's trajectory (``warm_start``: a two-domain one resampled in time, or a
    four-domain one of this layout). ``stance_pieces``: see :func:`build_mc_outputs`."""
    from framework.gaitopt.command import (
        GaitOptError,
        OptimizeResult,
        _header,
        cache_key,
        default_cache_dir,
        from_cache,
        load_inputs,
        report_path,
        solution_from_trajectory,
        write_gait_yaml,
    )

    warm: Solution | None = None
    report_in: dict[str, Any] = {}
    try:
        if warm_start is not None:
            report_in = json.loads(Path(warm_start).read_text())
            traj = report_in["trajectory"]
            warm = (solution_from_mc_trajectory(traj, options) if "ph" in traj["domains"]
                    else solution_from_trajectory(traj))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise GaitOptError(f"warm start {warm_start}: not a two-domain gait optimisation report "
                           f"nor a multicontact one with this layout ({exc})") from exc
    out_path = Path(out)
    inputs = load_inputs(subject, device, options.terrain)
    key = cache_key(inputs, options, warm_start) + ("-pieces" if stance_pieces else "")
    cdir = cache_dir or default_cache_dir()
    hit = from_cache(cdir, key, out_path) if use_cache else None
    if hit is not None:
        return hit
    t0 = time.perf_counter()
    problem = make_problem(inputs.subject, inputs.device, inputs.friction, options)
    sol = solve_multicontact(problem, warm, print_level)
    gait, report = build_mc_outputs(problem, sol, inputs, out_path.stem, key, time.perf_counter() - t0,
                                    stance_pieces)
    report["warm_start"] = None if warm_start is None else {
        "report": str(warm_start), "code_version": report_in.get("code_version"),
        "cost_terms": report_in.get("cost_terms"), "resampled": "in time onto the four domains"}
    if not all(math.isfinite(c) for d in ("stance", "non_stance") for j in gait[d].values()
               for c in (j if isinstance(j, list) else [x for p in j["pieces"] for x in p])):
        raise GaitOptError(f"IPOPT ended with {sol.status} and non-finite coefficients: nothing written")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    write_gait_yaml(gait, out_path, _header(report))
    report_path(out_path).write_text(json.dumps(report, indent=1))
    if report["converged"] and use_cache:
        cdir.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(out_path, cdir / f"{key}.yaml")
        shutil.copyfile(report_path(out_path), cdir / f"{key}.report.json")
    return OptimizeResult(gait, report, cache_hit=False)


def refit_report(report_file: str | Path, out: str | Path,
                 stance_pieces: bool = True) -> tuple[dict[str, Any], dict[str, Any]]:
    """Rewrite a multicontact gait file's curves from the optimum its report stores (the same
    NLP and optimum: no solve). The report keeps the solver's record (status, residuals,
    costs, trajectory) and gets the new fit errors, the single-curve ones beside them."""
    from framework.gaitopt.command import _header, load_inputs, report_path, write_gait_yaml

    rpath = Path(report_file)
    stored = json.loads(rpath.read_text())
    if stored.get("contact_model") != "multicontact":
        raise ValueError(f"{rpath}: not a multicontact report (contact_model {stored.get('contact_model')!r})")
    options = GaitOptOptions.model_validate(stored["options"])
    # by name (configs/): the stored paths are those of the checkout that solved it
    inputs = load_inputs(stored["subject"]["name"], stored["device"]["name"], options.terrain)
    problem = make_problem(inputs.subject, inputs.device, inputs.friction, options)
    sol = solution_from_mc_trajectory(stored["trajectory"], options)
    sol.residuals = dict(stored["residuals"])
    out_path = Path(out)
    gait, fresh = build_mc_outputs(problem, sol, inputs, out_path.stem, stored["cache_key"], stored["wall_time_s"],
                                    stance_pieces)
    report = dict(stored)
    report["gait"] = out_path.stem
    for k in ("bezier_fit", "bezier_fit_single_stance_curve", "phase"):
        report[k] = fresh[k]
    report["refit"] = {"from": rpath.name, "what": "curves refitted to the stored optimum (no solve)"}
    write_gait_yaml(gait, out_path, _header(report))
    report_path(out_path).write_text(json.dumps(report, indent=1))
    return gait, report
