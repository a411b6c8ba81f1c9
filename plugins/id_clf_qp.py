"""The ID-CLF-QP knee controller family (paper eq. ID-CLF-QP+Ff+Fg).

One implementation, three registered names that differ only in where the forces
come from:

- ``id_clf_qp``: ground Fz, My measured (insole), horizontal ground force a
  decision variable held by the soft x contact row, socket wrench F_f measured
  (load cell).
- ``id_clf_qp_no_sensor``: ground wrench from the soft holonomic rows, F_f = 0.
- ``id_clf_qp_force_estimate``: ground wrench holonomic, F_f from a moving
  average (window 30) of the socket-wrench residual of the model.

Decision variables x = (qdd[5], u_knee, lambda[3], delta). The ankle torque
decided earlier in the tick enters as known. Cost:
w_out |J_y qdd + b_y - nu_pd|^2 + sum_i w_i |J_c,i qdd + Jdot_c,i qd|^2
+ rho delta^2 + sigma |x - x_prev|^2, subject to the dynamics, the CLF row
relaxed by delta >= 0, and the knee torque box. ``docs/decisions/control.md``
gives the reasons for each choice.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from framework.clf import ResClf, ScalarClf
from framework.config.base import StrictModel, bounded
from framework.controller import ControlInputs, Controller, ControllerContext
from framework.estimation import SocketForceEstimator
from framework.gait import Gait, load_gait, resolve_gait_path
from framework.model import KNEE_INDEX, NQ, DeviceModel
from framework.signals import ControllerOutput, Domain, EstimatedState, FloatArray, QpStatus
from plugins.qp_backends import INF, make_backend

N_VAR = NQ + 1 + 3 + 1
U, LAM, DELTA = NQ, slice(NQ + 1, NQ + 4), NQ + 4
ForceSource = Literal["sensed", "holonomic_zero", "holonomic_estimate"]


class IdClfQpConfig(StrictModel):
    epsilon: float = bounded(0.1, ge=0.01, le=0.99, description="RES-CLF convergence rate parameter")
    q_diag: tuple[float, float] = Field((1.0, 1.0), description="CARE weight Q = diag(q_y, q_yd)")
    gamma: float | None = Field(None, gt=0.0, description="CLF rate; default c3 = lmin(Q)/lmax(P)")
    kp: float | None = Field(None, ge=0.0, description="nu_pd stiffness [1/s^2]; default from the CARE")
    kd: float | None = Field(None, ge=0.0, description="nu_pd damping [1/s]; default from the CARE")
    sigma: float = bounded(1e-9, ge=0.0, le=1.0, description="regularisation toward the previous solution")
    rho: float = bounded(1.0, ge=0.0, le=1e6, description="weight on delta^2")
    w_output: float = bounded(1.0, ge=0.0, le=1e4, description="weight of the output row")
    w_contact: float = bounded(100.0, ge=0.0, le=1e6, description="soft contact rows (unmeasured components)")
    w_contact_measured: float = bounded(0.0, ge=0.0, le=1e6,
                                        description="contact rows whose wrench is measured (sensed variant)")
    clf_mode: Literal["constraint", "cost"] = Field("constraint", description="CLF row as inequality or cost")
    w_clf_cost: float = bounded(1e-3, ge=0.0, le=1e3, description="weight on Vdot in cost mode")
    backend: str = Field("daqp_native", description="daqp_native or a qpsolvers solver name")
    warm_start: bool = True
    include_armature: bool = Field(True, description="add reflected rotor inertia to the model's D")
    phase_in_jacobian: bool = Field(True, description="J_y includes -dy_d/dtau * dtau/dq")
    swing_socket: Literal["zero", "pinned"] = Field(
        "zero", description="non-stance socket model for the holonomic variants: zero = F_f 0 (paper), "
        "pinned = socket held by a soft constraint (stronger baseline)")
    torque_limit_scale: float = bounded(1.0, ge=0.05, le=1.0, description="fraction of the peak torque")
    force_window: int | None = Field(None, ge=1, le=500, description="estimate window; default estimation config")


class IdClfQp(Controller):
    """Force-sensing ID-CLF-QP on the knee."""

    Config: ClassVar[type[StrictModel]] = IdClfQpConfig
    needs: ClassVar[frozenset[str]] = frozenset({"joints", "load_cell", "insole", "imu"})
    force_source: ClassVar[ForceSource] = "sensed"

    def __init__(self, config: StrictModel, slot: str) -> None:
        super().__init__(config, slot)
        assert isinstance(config, IdClfQpConfig)
        self.params: IdClfQpConfig = config
        self.clf = ResClf.build(np.diag(config.q_diag), config.epsilon, config.gamma)
        kp, kd = self.clf.pd_gains()
        self.kp = float(kp[0, 0]) if config.kp is None else config.kp
        self.kd = float(kd[0, 0]) if config.kd is None else config.kd
        self.scalar = ScalarClf.of(self.clf)
        self.backend = make_backend(config.backend, N_VAR, NQ, 1, config.warm_start)
        self._h = np.zeros((N_VAR, N_VAR))
        self._f = np.zeros(N_VAR)
        self._lb = np.full(N_VAR, -INF)
        self._ub = np.full(N_VAR, INF)
        self._a_eq = np.zeros((NQ, N_VAR))
        self._b_eq = np.zeros(NQ)
        self._a_in = np.zeros((1, N_VAR))
        self._b_in = np.zeros(1)
        self._ek = np.zeros(NQ)
        self._ek[KNEE_INDEX] = 1.0
        self._w = np.zeros(3)
        self._hq = np.zeros((NQ, NQ))
        self._wjc = np.zeros((3, NQ))
        self.x_prev = np.zeros(N_VAR)
        self.last_x: FloatArray | None = None
        self.last_ff = np.zeros(3)
        self.gait: Gait | None = None
        self.model: DeviceModel | None = None
        self.u_max = 0.0
        self.force_estimator: SocketForceEstimator | None = None
        self._qd_prev: FloatArray | None = None
        self._u_prev = np.zeros(2)
        self._jc_prev = np.zeros((3, NQ))
        self._dt = 0.006

    def commanded_joints(self) -> tuple[str, ...]:
        return ("knee",)

    def configure(self, context: ControllerContext) -> None:
        if context.gait_file is None:
            raise ValueError(f"{type(self).__name__} needs a gait file (run config 'gait:')")
        self.gait = load_gait(resolve_gait_path(context.gait_file, context.base_dir or Path.cwd()))
        self.model = DeviceModel(context.device, include_armature=self.params.include_armature)
        self.u_max = context.device.joints.knee.torque_limit_nm * self.params.torque_limit_scale
        self._dt = 1.0 / context.rate_hz
        window = self.params.force_window
        if window is None:
            est = context.extras.get("estimation")
            window = int(getattr(est, "force_estimator_window", 30))
        self.force_estimator = SocketForceEstimator(window)

    def activate(self, state: EstimatedState) -> None:
        self.x_prev[:] = 0.0
        self._qd_prev = None
        self._u_prev[:] = 0.0
        if self.force_estimator is not None:
            self.force_estimator.reset()

    # ------------------------------------------------------------------ pieces

    def _fail(self, status: QpStatus, reason: str, clf_v: float = math.nan,
              clf_bound: float = math.nan, solve_time_s: float = 0.0) -> ControllerOutput:
        return ControllerOutput({"knee": math.nan}, clf_v=clf_v, clf_bound=clf_bound, qp_status=status,
                                solve_time_s=solve_time_s, ok=False, reason=reason)

    def _forces(self, state: EstimatedState, stance: bool, model: DeviceModel) -> str:
        """Set lambda bounds, contact weights and F_f; returns an error reason or ''."""
        p = self.params
        lb, ub, w = self._lb, self._ub, self._w
        if self.force_source == "sensed":
            sw, gr = state.socket_wrench, state.ground
            if not all(math.isfinite(v) for v in (sw[0], sw[1], sw[2], gr[1], gr[2])):
                return "measured forces missing"
            self.last_ff[:] = state.socket_wrench
            lb[LAM.start] = -INF if stance else 0.0
            ub[LAM.start] = INF if stance else 0.0
            lb[LAM.start + 1:LAM.stop] = state.ground[1:]
            ub[LAM.start + 1:LAM.stop] = state.ground[1:]
            w[:] = (p.w_contact if stance else 0.0, p.w_contact_measured, p.w_contact_measured)
            if not stance:
                w[1:] = 0.0
            return ""
        free = stance or p.swing_socket == "pinned"
        lb[LAM] = -INF if free else 0.0
        ub[LAM] = INF if free else 0.0
        w[:] = p.w_contact if free else 0.0
        if self.force_source == "holonomic_zero":
            self.last_ff[:] = 0.0
        else:
            self.last_ff[:] = self._estimate_ff(state, model)
        return ""

    def _estimate_ff(self, state: EstimatedState, model: DeviceModel) -> FloatArray:
        """Socket rows of the dynamics residual with the previous tick's torque and wrench."""
        assert self.force_estimator is not None
        if self._qd_prev is None:
            self._qd_prev = state.qd.copy()
        qdd = (state.qd - self._qd_prev) / self._dt
        self._qd_prev = state.qd.copy()
        lam = self.x_prev[LAM]
        resid = model.D @ qdd + model.H - model.B @ self._u_prev - self._jc_prev.T @ lam
        return self.force_estimator.update(resid[0:3])

    def _output(self, state: EstimatedState, model: DeviceModel,
                stance: bool) -> tuple[float, float, float, float, FloatArray, float]:
        """(y, ydot, y_d, yd_dot, J_y, b_y) of the knee output."""
        assert self.gait is not None
        ph = self.gait.phase
        tau = state.phase
        yd, dyd, ddyd = self.gait.desired(state.domain, "knee", tau)
        inside = 0.0 < tau < 1.0
        jy = self._ek.copy()
        if stance:
            span = ph.stance_socket_x_end_m - ph.stance_socket_x_start_m
            grad = (model.J_f[0] - model.J_h[0]) / span if inside else np.zeros(NQ)
            taud = float(grad @ state.qd)
            drift = -float(model.Jdot_h_qd[0]) / span if inside else 0.0
        else:
            grad = np.zeros(NQ)
            taud = 1.0 / ph.non_stance_duration_s if inside else 0.0
            drift = 0.0
        by = -ddyd * taud * taud
        if self.params.phase_in_jacobian:
            jy -= dyd * grad
            by -= dyd * drift
        q, qd = state.q, state.qd
        return (float(q[KNEE_INDEX]) - yd, float(qd[KNEE_INDEX]) - dyd * taud, yd, dyd * taud, jy, by)

    def _assemble(self, model: DeviceModel, jc: FloatArray, jdc: FloatArray, jy: FloatArray,
                  by: float, nu: float, u_ankle: float, clf: tuple[float, float, float]) -> None:
        p = self.params
        v, lf, lg = clf
        h, f = self._h, self._f
        w = self._w
        h.fill(0.0)
        hq = self._hq
        np.outer(jy, jy, out=hq)
        hq *= 2.0 * p.w_output
        np.multiply(jc, w[:, None], out=self._wjc)
        self._wjc *= 2.0
        hq += jc.T @ self._wjc
        h[:NQ, :NQ] = hq
        f[:NQ] = (2.0 * p.w_output * (by - nu)) * jy + self._wjc.T @ jdc
        f[NQ:] = 0.0
        h[DELTA, DELTA] += 2.0 * p.rho
        h.flat[:: N_VAR + 1] += 2.0 * p.sigma
        f -= 2.0 * p.sigma * self.x_prev
        a = self._a_eq
        a[:, :NQ] = model.D
        a[:, U] = -model.B[:, 0]
        a[:, LAM] = -jc.T
        self._b_eq[:] = -model.H + model.B[:, 1] * u_ankle + model.J_f.T @ self.last_ff
        self._lb[U], self._ub[U] = -self.u_max, self.u_max
        if p.clf_mode == "constraint":
            self._a_in[0, :NQ] = lg * jy
            self._a_in[0, DELTA] = -1.0
            self._b_in[0] = -self.scalar.rate * v - lf - lg * by
            self._lb[DELTA], self._ub[DELTA] = 0.0, INF
        else:
            f[:NQ] += p.w_clf_cost * lg * jy
            self._a_in[0, :] = 0.0
            self._b_in[0] = INF
            self._lb[DELTA] = self._ub[DELTA] = 0.0

    # ------------------------------------------------------------------ tick

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        model = self.model
        if model is None or self.gait is None:
            return self._fail(QpStatus.FAILED, "not configured")
        state = inputs.state
        if not state.valid:
            return self._fail(QpStatus.NOT_APPLICABLE, f"state invalid: {state.reason}")
        model.compute(state.q, state.qd)
        stance = state.domain == Domain.STANCE
        reason = self._forces(state, stance, model)
        if reason:
            return self._fail(QpStatus.NOT_APPLICABLE, reason)
        pinned = not stance and self.force_source != "sensed" and self.params.swing_socket == "pinned"
        jc = model.J_f if pinned else model.J_h
        jdc = np.zeros(3) if pinned else model.Jdot_h_qd
        y, ydot, yd, yd_dot, jy, by = self._output(state, model, stance)
        nu = -self.kp * y - self.kd * ydot
        clf = self.scalar.terms(y, ydot)
        u_ankle = float(inputs.known_torques_nm.get("ankle", 0.0))
        self._assemble(model, jc, jdc, jy, by, nu, u_ankle, clf)
        res = self.backend.solve(self._h, self._f, self._lb, self._ub, self._a_eq, self._b_eq,
                                 self._a_in, self._b_in, self.x_prev)
        v, lf, lg = clf
        bound = -self.scalar.rate * v
        if res.x is None:
            return self._fail(res.status, f"QP {res.status.name.lower()} ({self.backend.name})",
                              clf_v=v, clf_bound=bound, solve_time_s=res.solve_time_s)
        x = res.x
        self.x_prev[:] = x
        self.last_x = x
        self._u_prev[:] = (x[U], u_ankle)
        self._jc_prev[:] = jc
        vdot = lf + lg * (float(jy @ x[:NQ]) + by)
        return ControllerOutput({"knee": float(x[U])}, clf_v=v, clf_vdot=vdot, clf_bound=bound,
                                delta=float(x[DELTA]), qp_status=res.status,
                                qp_iterations=res.iterations, solve_time_s=res.solve_time_s,
                                desired_rad={"knee": yd}, desired_vel_rad_s={"knee": yd_dot})


class IdClfQpNoSensor(IdClfQp):
    """No-sensor ID-CLF-QP: holonomic ground wrench, F_f = 0."""

    needs: ClassVar[frozenset[str]] = frozenset({"joints", "imu"})
    force_source: ClassVar[ForceSource] = "holonomic_zero"


class IdClfQpForceEstimate(IdClfQp):
    """Force-estimating ID-CLF-QP: holonomic ground wrench, F_f moving-average estimate."""

    needs: ClassVar[frozenset[str]] = frozenset({"joints", "imu"})
    force_source: ClassVar[ForceSource] = "holonomic_estimate"


__all__ = ["IdClfQp", "IdClfQpConfig", "IdClfQpForceEstimate", "IdClfQpNoSensor"]
