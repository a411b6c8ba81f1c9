"""The ID-CLF-QP knee controller family (paper eq. ID-CLF-QP+Ff+Fg).

One implementation, three registered names that differ only in where the forces
come from:

- ``id_clf_qp``: ground Fz, My measured (insole), horizontal ground force a
  decision variable held by the soft x contact row, socket wrench F_f measured
  (load cell).
- ``id_clf_qp_no_sensor``: ground wrench from the soft holonomic rows, F_f = 0.
- ``id_clf_qp_force_estimate``: ground wrench holonomic, F_f from a joint
  least-squares fit of the socket and ground wrenches to the model's residual
  (measured accelerations and torques), averaged over 30 ticks
  (:class:`framework.estimation.SocketWrenchObserver`).

Decision variables x = (qdd[5], u_knee, lambda[3], delta). The ankle torque
decided earlier in the tick enters as known. Cost:
w_out |J_y qdd + b_y - nu_pd|^2 + sum_i w_i |J_c,i qdd + Jdot_c,i qd|^2
+ rho delta^2 + sigma |x - x_prev|^2, subject to the dynamics, the CLF row
relaxed by delta >= 0, and the knee torque box. ``docs/decisions/control.md``
gives the reasons for each choice. ``friction_model: device`` (off by default: the paper's
model) adds the joints' friction and gear losses to the model's H
(:class:`framework.model.JointFriction`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from math import isfinite
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from framework._estimation_kernel import compiled_entry
from framework.clf import ResClf, ScalarClf
from framework.config.base import StrictModel, bounded
from framework.controller import ControlInputs, Controller, ControllerContext
from framework.estimation import FLAT_FOOT_RAD, SocketWrenchObserver
from framework.gait import (
    SWITCH_BLEND_S,
    Bezier,
    Gait,
    StancePhase,
    SwitchBlend,
    load_gait,
    resolve_gait_path,
)
from framework.limits import JointLimits
from framework.model import ANKLE_INDEX, KNEE_INDEX, NQ, DeviceModel, JointFriction
from framework.signals import ControllerOutput, Domain, EstimatedState, FloatArray, QpStatus
from plugins import _kernels
from plugins._barrier import JointBarrier, soft_range_barrier
from plugins._kernels import assemble_small, ctrl_tick, post_tick, qp_tick
from plugins.qp_backends import INF, DaqpNative, QpResult, make_backend

N_VAR = NQ + 1 + 3 + 1
#: with position_barrier: x = (x, s), the barrier's slack after the paper's variables, and two
#: inequality rows after the CLF's (qdd_knee - s <= high, -qdd_knee - s <= -low)
SLACK = N_VAR
_REDUCTION_REFUSED = (QpStatus.INFEASIBLE, QpStatus.MAX_ITER)
U, LAM, DELTA = NQ, slice(NQ + 1, NQ + 4), NQ + 4
_L0, _L1, _L2 = range(NQ + 1, NQ + 4)  # LAM's three entries, for element writes
ForceSource = Literal["sensed", "holonomic_zero", "holonomic_estimate"]
_STANCE = Domain.STANCE
_X_SHAPE, _X_STRIDES, _F64 = (N_VAR,), (8,), np.dtype(np.float64)  # the solver's x, contiguous
_Q_SHAPE = (NQ,)


def _native_vector(a: FloatArray) -> bool:
    """An array the compiled entry point may be given as it is: it checks no shape, and an
    int64 array (float64's item size) is read as float64 bits (measured: no error, wrong
    values). Strided arrays are copied too, so a kernel signature may ask for C layout."""
    return a.shape == _Q_SHAPE and a.dtype is _F64 and a.strides == _X_STRIDES


#: ctrl_tick without the dispatcher's per-call typing (~0.5 us): every array it gets is the
#: controller's, the model's or daqp's own buffer, or the state's q / qd checked per tick (_native_vector)
ctrl_tick_entry = compiled_entry(ctrl_tick)
post_tick_entry = compiled_entry(post_tick)  # its x is the solver's (N_VAR,) float64 result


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
    warm_start: bool = Field(False, description="warm start the solver from the previous solution "
                             "(native daqp: 1 iteration either way on gait problems, ~2 us slower)")
    include_armature: bool = Field(True, description="add reflected rotor inertia to the model's D")
    phase_in_jacobian: bool = Field(True, description="J_y includes -dy_d/dtau * dtau/dq")
    swing_socket: Literal["zero", "pinned"] = Field(
        "zero", description="non-stance socket model for the holonomic variants: zero = F_f 0 (paper), "
        "pinned = socket held by a soft constraint (stronger baseline)")
    torque_limit_scale: float = bounded(1.0, ge=0.05, le=1.0, description="fraction of the peak torque")
    force_window: int | None = Field(None, ge=1, le=500, description="estimate window; default estimation config")
    contact_point: Literal["pivot", "sole"] = Field(
        "pivot", description="stance contact Jacobian at the point the sole rests on (heel, sole point "
        "or toe, the estimator's rule) or always at the sole point (the paper's flat foot)")
    switch_blend_s: float = bounded(0.0, ge=0.0, le=0.5, description=(
        "0: off (default). > 0: the output's offset at a domain switch or phase clip fades out over "
        f"this time (framework.gait.SwitchBlend; {SWITCH_BLEND_S} s is the written-down choice). Off "
        "by default: with switch_blend_accel it removes the phase-clip steps (15 s events 156 -> 136) but "
        "raised the 40 s events at epsilon 0.1 (docs/decisions/walking.md, fourth pass)"))
    plan_within_limits: bool = Field(True, description=(
        "the QP's torque box is this tick's window of the safety layer's limits: the peak and the "
        "slew from the torque written last tick (framework/limits.py), so the safety layer passes "
        "the command unchanged (needs the context's limits: without them, the peak only); false: "
        "the peak only (the safety layer slew-limits it)"))
    switch_blend_accel: bool = Field(True, description=(
        "with switch_blend_s > 0: keep the output's acceleration continuous too (the blend's "
        "c''(0) takes the jump of the reference acceleration); false: y and y' only, the blend "
        "as first built (docs/decisions/walking.md, fourth pass)"))
    friction_model: Literal["none", "device"] = Field("none", description=(
        "none: the paper's model (no joint friction, no gear losses); device: the device file's "
        "Coulomb, viscous and (1 - efficiency) |u| losses (framework.model.JointFriction) added to "
        "H at the measured velocity, the load loss at the torque written last tick "
        "(docs/decisions/control.md, 'Friction in the QP's model')"))
    friction_velocity_window_s: float = bounded(0.001, ge=1e-4, le=0.05, description=(
        "the drive's velocity window: with the encoder's resolution the friction's smooth-sign width"))
    kernel: bool = Field(True, description=(
        "true: the tick from the model terms to the solver's input in one compiled call "
        "(plugins/_kernels.qp_tick, native daqp's C entry point; the same bits as the numpy path, "
        "docs/decisions/performance.md, 'Controller, compiled'); false: the numpy path"))
    position_barrier: bool = Field(False, description=(
        "plan the knee within its soft range: knee_ankle_id_clf_qp's exponential control barrier rows "
        "(plugins/_barrier.JointBarrier) on the knee's qdd, relaxed by one slack. Off by default (the "
        "paper's QP). Needs the safety layer's limits in the controller context: without them it is "
        "off (as knee_ankle_id_clf_qp's). On: the numpy path (the compiled tick's layout is fixed) "
        "(docs/decisions/control.md, 'Soft-range barrier on the knee QP')"))
    w_barrier_slack: float = bounded(1e6, ge=1.0, le=1e9, description=(
        "weight on the barrier slack^2 (knee_ankle_id_clf_qp's: four orders above w_contact)"))
    barrier_order: Literal[2, 3] = Field(3, description=(
        "3: with the jerk over one tick from last tick's qdd (knee_ankle_id_clf_qp's adopted order); "
        "2: hdd + k1 hd + k0 h >= 0"))


class IdClfQp(Controller[IdClfQpConfig]):
    """Force-sensing ID-CLF-QP on the knee."""

    Config: ClassVar[type[StrictModel]] = IdClfQpConfig
    needs: ClassVar[frozenset[str]] = frozenset({"joints", "load_cell", "insole", "imu"})
    force_source: ClassVar[ForceSource] = "sensed"

    def __init__(self, config: IdClfQpConfig, slot: str) -> None:
        super().__init__(config, slot)
        self.clf = ResClf.build(np.diag(config.q_diag), config.epsilon, config.gamma)
        kp, kd = self.clf.pd_gains()
        self.kp = float(kp[0, 0]) if config.kp is None else config.kp
        self.kd = float(kd[0, 0]) if config.kd is None else config.kd
        self.scalar = ScalarClf.of(self.clf)
        self.backend = make_backend(config.backend, N_VAR, NQ, 1, config.warm_start)
        # The constraint arrays are the backend's own buffers (views into what native daqp
        # reads): assembly writes them in place and nothing is copied before the solve.
        buf = self.backend.buffers
        assert buf is not None
        self._lb, self._ub, self._a_eq, self._b_eq, self._a_in, self._b_in = (
            buf.lb, buf.ub, buf.a_eq, buf.b_eq, buf.a_in, buf.b_in)
        # one workspace for the compiled tick: its header holds constants, and J_y / J_h,
        # x_prev, H and f are views into it that the numpy path uses as plain arrays
        self._ws = np.zeros(_kernels.WS_SIZE_OUTPUT)
        self._ws_out = self._ws[_kernels.O_OUT:_kernels.O_OUT + 8]  # ctrl_tick's results
        self._h = self._ws[_kernels.WS_H:_kernels.WS_F].reshape(N_VAR, N_VAR)
        self._f = self._ws[_kernels.WS_F:_kernels.WS_R]
        self._fused = False  # set in configure: the compiled tick applies
        self._fused_output = False  # ... and with the output, PD and CLF terms in it (ctrl_tick)
        self._ek = np.zeros(NQ)
        self._ek[KNEE_INDEX] = 1.0
        self.x_prev = self._ws[_kernels.WS_XPREV:_kernels.WS_H]
        self.last_x: FloatArray | None = None
        self.last_ff = self._ws[_kernels.O_FF:_kernels.O_FF + 3]  # (ctrl_tick reads it there)
        self.gait: Gait | None = None
        self.model: DeviceModel | None = None
        self.u_max = 0.0
        self.limits: JointLimits | None = None  # the knee's, from the context (plan_within_limits)
        # limits.window_within(u_max), rebuilt when either changes (tests set u_max directly)
        self._window_of: tuple[JointLimits | None, float, Callable[[float | None], tuple[float, float]] | None] \
            = (None, 0.0, None)
        self.window_retries = 0  # windowed QPs the solver refused, solved again on the full box
        self.force_estimator: SocketWrenchObserver | None = None
        self._u_prev = np.zeros(2)
        self._dt = 0.006
        self._blend = SwitchBlend(config.switch_blend_s)
        self._blend_acc = config.switch_blend_s > 0.0 and config.switch_blend_accel
        self._at_pivot = config.contact_point == "pivot"
        self._jp = np.zeros((3, NQ))
        self._jdp = np.zeros(3)
        self._pivot_rx = 0.0  # pivot minus sole point, world x, of this tick's contact
        self._heel_x = self._toe_x = 0.0
        self.friction: JointFriction | None = None  # set in configure with friction_model: device
        #: (knee, ankle) friction torque the last tick's model had in H (zeros without it)
        self.last_friction_nm = (0.0, 0.0)
        self._init_fast_path(config)
        self._init_barrier(config)

    def _init_barrier(self, p: IdClfQpConfig) -> None:
        """With position_barrier, a second problem of one more variable (the slack) and two more
        inequality rows: the paper's problem, assembled as without the option, is copied into it
        each tick (the paper's buffers and the compiled layout stay as they are)."""
        #: the knee's barrier (position_barrier on and the context's limits given), else None
        self.barrier: JointBarrier | None = None
        #: ticks solved with the barrier rows, ticks a row was active (binding), ticks the slack
        #: was used (relaxed: it moves the knee by more than 1 micro-rad in one tick)
        self.barrier_ticks = self.barrier_active = self.barrier_relaxed = 0
        #: the last barrier tick's (active, relaxed, slack [rad/s^2])
        self.last_barrier: tuple[bool, bool, float] | None = None
        self.barrier_retries = 0  # barrier problems daqp's equality reduction refused, solved without it
        self._relax_tol = 0.0
        self._s_prev = 0.0
        if not p.position_barrier:
            return
        n = N_VAR + 1
        self._bbackend = make_backend(p.backend, n, NQ, 3, p.warm_start)
        buf = self._bbackend.buffers
        assert buf is not None
        self._bbuf = buf
        buf.lb[SLACK], buf.ub[SLACK] = 0.0, INF
        buf.a_eq[:, SLACK] = 0.0
        buf.a_in[:, :] = 0.0
        buf.a_in[1, KNEE_INDEX], buf.a_in[1, SLACK] = 1.0, -1.0  # qdd - s <= high
        buf.a_in[2, KNEE_INDEX], buf.a_in[2, SLACK] = -1.0, -1.0  # -qdd - s <= -low
        self._bh = np.zeros((n, n))
        self._bf = np.zeros(n)
        self._bx_prev = np.zeros(n)
        # the slack's cost rows as knee_ankle_id_clf_qp's: w_b s^2 + sigma (s - s_prev)^2
        self._bh[SLACK, SLACK] = 2.0 * p.w_barrier_slack + 2.0 * p.sigma
        self._two_sigma = 2.0 * p.sigma

    def _init_fast_path(self, p: IdClfQpConfig) -> None:
        """Cache parameters as plain floats and preallocate the per-tick scratch arrays.

        The whole cost is one stacked least-squares form 1/2 |R x + r|^2 (constant terms
        dropped): R rows are the output row sqrt(2 w_out) J_y, the contact rows
        sqrt(2 w_c) J_c, the regularisation sqrt(2 sigma) I and sqrt(2 rho) on delta;
        r = (sqrt(2 w_out)(b_y - nu), sqrt(2 w_c) Jdot_c qd, -sqrt(2 sigma) x_prev, 0).
        Then H = R^T R and f = R^T r: two products instead of a dozen small updates.
        """
        self._rate = self.scalar.rate
        self._kernel = True  # plugins/_kernels.assemble_small for the common case (False: numpy only)
        self._c_out = math.sqrt(2.0 * p.w_output)
        self._clf_cost = p.clf_mode == "cost"
        self._w_clf_cost = p.w_clf_cost
        self._phase_in_jacobian = p.phase_in_jacobian
        self._pinned_swing = p.swing_socket == "pinned"
        self._sensed = self.force_source == "sensed"
        self._estimate = self.force_source == "holonomic_estimate"
        # sqrt(2 w) of the three contact rows per case
        self._sw_sensed_stance = (math.sqrt(2.0 * p.w_contact), math.sqrt(2.0 * p.w_contact_measured),
                                  math.sqrt(2.0 * p.w_contact_measured))
        self._sw_contact = (math.sqrt(2.0 * p.w_contact),) * 3
        self._sw_zero = (0.0, 0.0, 0.0)
        # the contact rows' weights as a (3, 1) column per case, picked (not copied) per tick
        self._sw_cols = {w: np.array(w)[:, None]
                         for w in (self._sw_sensed_stance, self._sw_contact, self._sw_zero)}
        self._sw_col = self._sw_cols[self._sw_zero]
        self._sw_f: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._ff: tuple[float, float, float] = (0.0, 0.0, 0.0)
        n_rows = _kernels.N_ROWS
        self._r = self._ws[_kernels.WS_R:_kernels.WS_RV].reshape(n_rows, N_VAR)
        self._rv = self._ws[_kernels.WS_RV:_kernels.WS_RV + n_rows]
        self._r_out, self._r_c = self._r[0, :NQ], self._r[1:4, :NQ]
        self._rv_head, self._rv_reg = self._rv[0:4], self._rv[4:4 + N_VAR]
        self._neg_sqrt_2sigma = -math.sqrt(2.0 * p.sigma)
        self._r[4:4 + N_VAR] = math.sqrt(2.0 * p.sigma) * np.eye(N_VAR)
        self._r[4 + N_VAR, DELTA] = math.sqrt(2.0 * p.rho)
        self._f5 = self._f[:NQ]
        self._tmp5 = np.zeros(NQ)
        # J_y (row 0, written by _output) stacked on J_h (rows 1-3, written by the model):
        # the four weighted cost rows are one multiply by a per-case column (c_out, sqrt(2 w_c))
        self._jyc = self._ws[_kernels.WS_JYC:_kernels.WS_XPREV].reshape(4, NQ)
        self._jy = self._jyc[0]
        self._r_head = self._r[0:4, :NQ]
        self._scale_cols = {w: np.array((self._c_out, *w))[:, None]
                            for w in (self._sw_sensed_stance, self._sw_contact, self._sw_zero)}
        self._jh_stacked: FloatArray | None = None  # the model's J_h once bound to the stack
        self._grad = np.zeros(NQ)
        self._zero3 = np.zeros(3)
        self._a_eq_d = self._a_eq[:, :NQ]
        self._a_eq_lam = self._a_eq[:, LAM]
        self._a_in_q = self._a_in[0, :NQ]
        # constant parts of A_in and the delta bounds (parameters are frozen)
        if self._clf_cost:
            self._a_in[0, :] = 0.0
            self._b_in[0] = INF
            self._lb[DELTA] = self._ub[DELTA] = 0.0
        else:
            self._a_in[0, DELTA] = -1.0
            self._lb[DELTA], self._ub[DELTA] = 0.0, INF

    def commanded_joints(self) -> tuple[str, ...]:
        return ("knee",)

    def configure(self, context: ControllerContext) -> None:
        if context.gait_file is None:
            raise ValueError(f"{type(self).__name__} needs a gait file (run config 'gait:')")
        self.gait = load_gait(resolve_gait_path(context.gait_file, context.base_dir or Path.cwd()))
        self.model = DeviceModel(context.device, include_armature=self.config.include_armature)
        # D lands in the dynamics rows and J_h under the output row: no copies per tick
        self.model.write_terms_into(d=self._a_eq_d, j_h=self._jyc[1:4])
        self._jh_stacked = self.model.J_h
        self.u_max = context.device.joints.knee.torque_limit_nm * self.config.torque_limit_scale
        self.limits = context.limits.get("knee") if self.config.plan_within_limits else None
        # the controller's device file, as every other model parameter (the plant's is perturbed)
        self.friction = (JointFriction.from_device(context.device, self.config.friction_velocity_window_s)
                         if self.config.friction_model == "device" else None)
        self._dt = 1.0 / context.rate_hz
        window = self.config.force_window
        if window is None:
            window = context.estimation.force_estimator_window
        self.force_estimator = SocketWrenchObserver(context.device, window)
        ph = self.gait.phase
        self._phase = StancePhase(ph)  # the estimator's phase function (hip_x or socket_x)
        self._span = ph.span_m
        self._non_stance_s = ph.non_stance_duration_s
        self._knee_curves = (self.gait.curve(Domain.STANCE, "knee"),
                             self.gait.curve(Domain.NON_STANCE, "knee"))
        self._a_eq[:, U] = -self.model.B[:, 0]
        self._heel_x, self._toe_x = context.device.foot.heel_x_m, context.device.foot.toe_x_m
        # the barrier on the knee's soft range (as knee_ankle_id_clf_qp: the context's limits,
        # whether or not plan_within_limits; without them the option is off)
        knee_limits = context.limits.get("knee")
        self.barrier = (soft_range_barrier(context.device, self.config.include_armature, knee_limits, self.gait,
                                           "knee", KNEE_INDEX, self.config.barrier_order, context.rate_hz)
                        if self.config.position_barrier and knee_limits is not None else None)
        # relaxed: the slack moves the knee by more than 1e-6 rad over one tick (s dt^2 / 2)
        self._relax_tol = 2e-6 * context.rate_hz * context.rate_hz
        self._init_fused()

    def _init_fused(self) -> None:
        """Decide whether the compiled tick applies, and write its constants. It needs native
        daqp's C entry point on cold solves (it writes daqp's arrays and calls it straight),
        the model bound to the QP's rows, a constant J_f (every variant on the device model)
        and numba's BLAS giving numpy's bits (``_kernels.BLAS_AGREES``): then it gives the
        numpy path's bits."""
        assert self.model is not None
        backend, p, ws = self.backend, self.config, self._ws
        self._fused = bool(p.kernel and _kernels.BLAS_AGREES
                           and isinstance(backend, DaqpNative) and backend.c_solver is not None
                           and not p.warm_start and self.model.D is self._a_eq_d and self.model.jf_constant
                           and self.barrier is None)  # the barrier's problem is the numpy path's
        if not self._fused:
            return
        assert isinstance(backend, DaqpNative)
        self._daqp = (backend.A, backend.bu, backend.bl, backend.sense)
        k = _kernels
        ws[k.K_AT_PIVOT] = float(self._at_pivot)
        ws[k.K_SENSED] = float(self._sensed)
        ws[k.K_PINNED] = float(self._pinned_swing)
        ws[k.K_HEEL_X], ws[k.K_TOE_X], ws[k.K_FLAT] = self._heel_x, self._toe_x, FLAT_FOOT_RAD
        ws[k.K_NEG_SQRT_2SIGMA] = self._neg_sqrt_2sigma
        ws[k.K_RATE] = self._rate
        ws[k.K_CLF_COST], ws[k.K_W_CLF] = float(self._clf_cost), self._w_clf_cost
        ws[k.K_SW_SENSED:k.K_SW_SENSED + 3] = self._sw_sensed_stance
        ws[k.K_SW_CONTACT:k.K_SW_CONTACT + 3] = self._sw_contact
        ws[k.K_C_OUT] = self._c_out
        self._init_fused_output()

    def _init_fused_output(self) -> None:
        """Whether the output, the PD term and the CLF terms go into the compiled tick too
        (``_kernels.ctrl_tick``), and its constants: with the switch blend off (its correction
        is then exactly 0: the Python's ``y - 0.0`` is ``y``) and Horner curves that fit."""
        assert self.model is not None
        k, ws = _kernels, self._ws
        curves = self._knee_curves
        self._fused_output = bool(
            self._fused and self.config.switch_blend_s == 0.0 and KNEE_INDEX == k.KNEE
            and all(isinstance(c, Bezier) and len(c._c0) <= k.MAX_COEFFS for c in curves))
        if not self._fused_output:
            return
        ws[k.O_KP], ws[k.O_KD] = self.kp, self.kd
        sc = self.scalar
        ws[k.O_P11], ws[k.O_P12], ws[k.O_P22] = sc.p11, sc.p12, sc.p22
        ws[k.O_SPAN], ws[k.O_NS_S] = self._span, self._non_stance_s
        ws[k.O_THIGH] = self._phase.thigh
        ws[k.O_PHASE_JAC] = float(self._phase_in_jacobian)
        ws[k.O_JF0:k.O_JF0 + NQ] = self.model.J_f[0]
        for i, curve in enumerate(curves):
            for d, coeffs in enumerate((curve._c0, curve._c1, curve._c2)):
                slot = 3 * i + d
                ws[k.O_NCOEF + slot] = len(coeffs)
                base = k.O_COEFFS + slot * k.MAX_COEFFS
                ws[base:base + len(coeffs)] = coeffs

    def activate(self, state: EstimatedState) -> None:
        self._blend.reset()
        self.x_prev[:] = 0.0
        self._s_prev = 0.0
        self._u_prev[:] = 0.0
        if self.force_estimator is not None:
            self.force_estimator.reset()

    # ------------------------------------------------------------------ pieces

    def _fail(self, status: QpStatus, reason: str, clf_v: float = math.nan,
              clf_bound: float = math.nan, solve_time_s: float = 0.0) -> ControllerOutput:
        return ControllerOutput({"knee": math.nan}, clf_v=clf_v, clf_bound=clf_bound, qp_status=status,
                                solve_time_s=solve_time_s, ok=False, reason=reason)

    @staticmethod
    def _measured(state: EstimatedState) -> tuple[float, float, float, float, float]:
        """(F_f x, z, pitch; ground F_z, M_y) as measured, for both update paths."""
        f0, f1, f2 = state.socket_wrench.tolist()
        _, g1, g2 = state.ground.tolist()
        return f0, f1, f2, g1, g2

    def _forces(self, inputs: ControlInputs, stance: bool, model: DeviceModel) -> str:
        """Set lambda bounds, contact-row weights and F_f; returns an error reason or ''."""
        state = inputs.state
        if self._sensed:
            f0, f1, f2, g1, g2 = self._measured(state)
            if not (isfinite(f0) and isfinite(f1) and isfinite(f2) and isfinite(g1) and isfinite(g2)):
                return "measured forces missing"
            self.last_ff[:] = state.socket_wrench
            self._ff = (f0, f1, f2)
            # lambda_x free in stance (held by the soft x contact row), measured Fz, My fixed
            g2 += self._pivot_rx * g1  # the measured moment (about the sole point) about the pivot
            lb, ub = self._lb, self._ub  # element writes: a 3-slice from a tuple costs ~3x more
            lb[_L0], ub[_L0] = (-INF, INF) if stance else (0.0, 0.0)
            lb[_L1] = ub[_L1] = g1
            lb[_L2] = ub[_L2] = g2
            self._sw_f = w = self._sw_sensed_stance if stance else self._sw_zero
            self._sw_col = self._sw_cols[w]
            return ""
        free = stance or self._pinned_swing
        self._lb[LAM] = -INF if free else 0.0
        self._ub[LAM] = INF if free else 0.0
        self._sw_f = w = self._sw_contact if free else self._sw_zero
        self._sw_col = self._sw_cols[w]
        if self._estimate:
            self.last_ff[:] = self._estimate_ff(inputs, model)
        else:
            self.last_ff[:] = 0.0
        f0, f1, f2 = self.last_ff.tolist()
        self._ff = (f0, f1, f2)
        return ""

    def _estimate_ff(self, inputs: ControlInputs, model: DeviceModel) -> FloatArray:
        """F_f from the rows of the model that carry the load (see SocketWrenchObserver),
        with the joints' measured torques (the previous command where a drive reports none)."""
        assert self.force_estimator is not None
        joints = inputs.sensors.joints
        torques = []
        for i, name in enumerate(("knee", "ankle")):
            js = joints.get(name)
            tau = js.torque_nm if js is not None and math.isfinite(js.torque_nm) else math.nan
            torques.append(tau if math.isfinite(tau) else float(self._u_prev[i]))
        return self.force_estimator.update(model, inputs.state, (torques[0], torques[1]), self._dt,
                                           inputs.sensors.imu)

    def _contact(self, state: EstimatedState, model: DeviceModel,
                 stance: bool) -> tuple[FloatArray, FloatArray]:
        """(J_c, Jdot_c qd) of the stance contact at the point the sole rests on: the heel when
        toe-up, the toe when toe-down, the sole point within FLAT_FOOT_RAD of flat (the
        estimator's rule, so the base it rolls and the QP's constraint agree). The ground wrench
        lambda then acts at that point. P = S + r on the foot, r = px (cos a, -sin a):
        J_P = J_S + (r_z, -r_x, 0) J_S,pitch and
        Jdot_P qd = Jdot_S qd + (r_z, -r_x, 0) Jdot_S,pitch qd - w^2 (r_x, r_z, 0)."""
        self._pivot_rx = 0.0
        if not (stance and self._at_pivot):
            return model.J_h, model.Jdot_h_qd
        q = state.q
        foot = q.item(2) + q.item(3) - q.item(4)  # > 0: toe down (docs/conventions.md)
        if foot < -FLAT_FOOT_RAD:
            px = self._heel_x
        elif foot > FLAT_FOOT_RAD:
            px = self._toe_x
        else:
            return model.J_h, model.Jdot_h_qd
        rx, rz = px * math.cos(foot), -px * math.sin(foot)
        jh, jp, jdp = model.J_h, self._jp, self._jdp
        jp[:] = jh
        jp[0] += rz * jh[2]
        jp[1] -= rx * jh[2]
        w = float(np.dot(jh[2], state.qd))
        d0, d1, d2 = model.Jdot_h_qd.tolist()
        jdp[0] = d0 + rz * d2 - w * w * rx
        jdp[1] = d1 - rx * d2 - w * w * rz
        jdp[2] = d2
        self._pivot_rx = rx
        return jp, jdp

    def _output(self, state: EstimatedState, model: DeviceModel,
                stance: bool) -> tuple[float, float, float, float, FloatArray, float]:
        """(y, ydot, y_d, yd_dot, J_y, b_y) of the knee output.

        ``J_y`` is a buffer owned by the controller, overwritten by the next call.
        """
        tau = state.phase
        yd, dyd, ddyd = self._knee_curves[0 if stance else 1].evaluate(tau)
        jy = self._jy
        drift = 0.0
        if stance and 0.0 < tau < 1.0:
            span = self._span
            grad = self._grad  # span * d tau / d q = J_f,x - J_h,x (+ the hip's lever on the pitch)
            np.subtract(model.J_f[0], model.J_h[0], grad)
            pitch = state.q.item(2)
            dx_dpitch, pitch_drift = self._phase.pitch_terms(pitch, state.qd.item(2))
            grad[2] += dx_dpitch
            taud = float(np.dot(grad, state.qd)) / span
            drift = (pitch_drift - model.Jdot_h_qd.item(0)) / span
            if self._phase_in_jacobian:  # J_y = e_knee - dy_d/dtau * dtau/dq
                np.multiply(grad, -dyd / span, jy)
                jy[KNEE_INDEX] += 1.0
            else:
                jy[:] = self._ek
        else:
            # non-stance: time phase over the duration the estimator uses (it adapts it); it
            # advances from the lift-off tick (tau = 0) until it is clipped at 1
            taud = 0.0
            if not stance and tau < 1.0:
                expected = state.non_stance_duration_s
                taud = 1.0 / (expected if expected > 0.0 else self._non_stance_s)
            jy[:] = self._ek
        by = -ddyd * taud * taud
        if self._phase_in_jacobian:
            by -= dyd * drift
        yd_dot = dyd * taud
        y, ydot = state.q.item(KNEE_INDEX) - yd, state.qd.item(KNEE_INDEX) - yd_dot
        # continuous through the domain switch: regulate y - c (c fades out), feed c'' forward
        # and in acceleration: the error's acceleration at the previous solution's qdd
        edd = float(np.dot(jy, self.x_prev[:NQ])) + by if self._blend_acc else math.nan
        c, cd, cdd = self._blend.correction(state.domain, tau, state.t_s, y, ydot, edd)
        return y - c, ydot - cd, yd, yd_dot, jy, by - cdd

    def _assemble(self, model: DeviceModel, jc: FloatArray, jdc: FloatArray, jy: FloatArray,
                  by: float, nu: float, u_ankle: float, clf: tuple[float, float, float]) -> None:
        """Write the QP of this tick into H, f and the backend's buffers."""
        v, lf, lg = clf
        c = self._c_out
        if self._kernel and model.D is self._a_eq_d and model.jf_constant:
            # one compiled call (plugins/_kernels.py: the same operations, so the same bits)
            s0, s1, s2 = self._sw_f
            f0, f1, f2 = self._ff
            assemble_small(jy, self._r, self._rv, self.x_prev, jdc, jc, self._a_eq, self._b_eq, model.H,
                           self._lb, self._ub, c, c * (by - nu), s0, s1, s2, self._neg_sqrt_2sigma,
                           f0, f1, f2, u_ankle, self.u_max)
            r = self._r
            np.dot(r.T, r, out=self._h)
            np.dot(r.T, self._rv, out=self._f)
            self._assemble_clf(jy, by, v, lf, lg)
            return
        if jc is self._jh_stacked and jy is self._jy:
            np.multiply(self._scale_cols[self._sw_f], self._jyc, self._r_head)
        else:  # J_c is another array (pinned swing: J_f) or the model is not bound to the stack
            np.multiply(jy, c, self._r_out)
            np.multiply(self._sw_col, jc, self._r_c)
        s0, s1, s2 = self._sw_f
        d0, d1, d2 = jdc.tolist()
        rv = self._rv  # element writes: cheaper than a 4-slice from a tuple
        rv[0] = c * (by - nu)
        rv[1] = s0 * d0
        rv[2] = s1 * d1
        rv[3] = s2 * d2
        np.multiply(self.x_prev, self._neg_sqrt_2sigma, self._rv_reg)
        r = self._r
        np.dot(r.T, r, out=self._h)
        np.dot(r.T, self._rv, out=self._f)
        # dynamics: D qdd - B_knee u - J_c^T lambda = -H + B_ankle u_ankle + J_f^T F_f
        if model.D is not self._a_eq_d:  # a model not bound to the rows (see configure)
            self._a_eq_d[:] = model.D
        np.negative(jc.T, self._a_eq_lam)
        if model.jf_constant:  # J_f^T F_f = (F_f, 0, 0)
            f0, f1, f2 = self._ff
            h0, h1, h2, h3, h4 = model.H.tolist()
            b = [f0 - h0, f1 - h1, f2 - h2, -h3, -h4]
            b[ANKLE_INDEX] += u_ankle  # B[:, 1] is the ankle unit column
            self._b_eq[:] = b
        else:
            np.dot(model.J_f.T, self.last_ff, out=self._tmp5)
            np.subtract(self._tmp5, model.H, self._b_eq)
            self._b_eq[ANKLE_INDEX] += u_ankle
        self._lb[U] = -self.u_max
        self._ub[U] = self.u_max
        self._assemble_clf(jy, by, v, lf, lg)

    def _assemble_clf(self, jy: FloatArray, by: float, v: float, lf: float, lg: float) -> None:
        """The CLF's part of the QP: a cost term on f, or the inequality row."""
        if self._clf_cost:
            np.multiply(jy, self._w_clf_cost * lg, self._tmp5)
            self._f5 += self._tmp5
        else:
            np.multiply(jy, lg, self._a_in_q)
            self._b_in[0] = -self._rate * v - lf - lg * by

    def _add_friction(self, inputs: ControlInputs, model: DeviceModel) -> None:
        """Friction and gear losses into the model's H (every path reads H: the numpy assembly,
        the compiled ticks and the force observer, whose residual then leaves them out of F_f).
        The load loss (1 - eta) |u| needs this tick's knee torque, a decision variable: the
        torque written last tick stands in for it (the plan moves it by at most the slew
        window, framework/limits.py), which keeps the row linear and the QP's size fixed. The
        ankle's torque is known this tick."""
        assert self.friction is not None
        applied = inputs.applied_nm.get("knee")
        u_knee = applied if applied is not None and isfinite(applied) else self.x_prev.item(U)
        u_ankle = float(inputs.known_torques_nm.get("ankle", 0.0))
        self.last_friction_nm = self.friction.add_to(model.H, inputs.state.qd, u_knee, u_ankle)

    def _window(self, inputs: ControlInputs) -> tuple[float, float] | None:
        """Narrow the torque box to what the safety layer passes this tick (None: not planning
        within the limits, or no written torque given, as in a hand-built ControlInputs)."""
        limits = self.limits
        if limits is None:
            return None
        applied = inputs.applied_nm.get("knee")
        if applied is None:
            return None
        window = limits.torque_window(applied, self.u_max)
        self._lb[U], self._ub[U] = window
        return window

    # ------------------------------------------------------------------ tick

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        model = self.model
        if model is None or self.gait is None:
            return self._fail(QpStatus.FAILED, "not configured")
        state = inputs.state
        if not state.valid:
            return self._fail(QpStatus.NOT_APPLICABLE, f"state invalid: {state.reason}")
        model.compute(state.q, state.qd)
        if self.friction is not None:
            self._add_friction(inputs, model)
        stance = state.domain == _STANCE
        if self._fused_output:
            return self._update_fused_output(inputs, state, model, stance)
        if self._fused:
            return self._update_fused(inputs, state, model, stance)
        jc, jdc = self._contact(state, model, stance)
        reason = self._forces(inputs, stance, model)
        if reason:
            return self._fail(QpStatus.NOT_APPLICABLE, reason)
        if not stance and not self._sensed and self._pinned_swing:
            jc, jdc = model.J_f, self._zero3
        y, ydot, yd, yd_dot, jy, by = self._output(state, model, stance)
        nu = -self.kp * y - self.kd * ydot
        clf = self.scalar.terms(y, ydot)
        u_ankle = float(inputs.known_torques_nm.get("ankle", 0.0))
        self._assemble(model, jc, jdc, jy, by, nu, u_ankle, clf)
        window = self._window(inputs)
        barrier = self.barrier
        if barrier is None:
            res = self.backend.solve_buffers(self._h, self._f, self.x_prev)
        else:
            res = self._solve_barrier(barrier, state)
        if res.x is None and window is not None:
            # the window is feasible (qdd is free) but an active-set solver may refuse a narrow
            # box: solve on the full box, then clamp u (a scalar convex problem: the clamp is the
            # windowed optimum's torque)
            self.window_retries += 1
            self._lb[U], self._ub[U] = -self.u_max, self.u_max
            if barrier is None:
                res = self.backend.solve_buffers(self._h, self._f, self.x_prev)
            else:
                res = self._solve_barrier(barrier, state)
        v, lf, lg = clf
        return self._result(res, window, v, lf, lg, jy, by, u_ankle, yd, yd_dot)

    def _solve_barrier(self, barrier: JointBarrier, state: EstimatedState) -> QpResult:
        """The assembled problem with the barrier's slack and rows; the result without the slack.
        A problem daqp's forced equality reduction calls infeasible, or on which it cycles to its
        iteration limit (measured on drawn states of the force-estimating variant: daqp without the
        reduction solves them in 6 iterations), is solved again without it (knee_ankle_id_clf_qp's
        retry: the problem is always feasible, qdd and the slack are free)."""
        n = N_VAR
        buf = self._bbuf
        buf.lb[:n] = self._lb
        buf.ub[:n] = self._ub
        buf.a_eq[:, :n] = self._a_eq
        buf.b_eq[:] = self._b_eq
        buf.a_in[0, :n] = self._a_in[0]
        buf.b_in[0] = self._b_in[0]
        x_prev = self.x_prev
        low, high = barrier.qdd_bounds(state.q.item(KNEE_INDEX), state.qd.item(KNEE_INDEX),
                                       x_prev.item(KNEE_INDEX))
        buf.b_in[1], buf.b_in[2] = high, -low
        h, f, xp = self._bh, self._bf, self._bx_prev
        h[:n, :n] = self._h
        f[:n] = self._f
        f[SLACK] = -self._two_sigma * self._s_prev
        xp[:n] = x_prev
        xp[SLACK] = self._s_prev
        backend = self._bbackend
        res = backend.solve_buffers(h, f, xp)
        if res.x is None and res.status in _REDUCTION_REFUSED and backend.name == "daqp_native":
            # imported here: that module imports this one
            from plugins.knee_ankle_id_clf_qp import daqp_without_reduction

            self.barrier_retries += 1
            t0 = time.perf_counter()
            x, iters = daqp_without_reduction(buf, h, f)
            dt = res.solve_time_s + time.perf_counter() - t0
            res = QpResult(x, res.status if x is None else QpStatus.SOLVED, res.iterations + iters, dt)
        x = res.x
        if x is None:
            return res
        # counted on the solved tick (the window's clamp of u does not move the rows' qdd)
        gap_high = high - x.item(KNEE_INDEX) + x.item(SLACK)
        gap_low = x.item(KNEE_INDEX) - low + x.item(SLACK)
        s = x.item(SLACK)
        active, relaxed = min(gap_high, gap_low) <= 1e-6, s > self._relax_tol
        self.barrier_ticks += 1
        self.barrier_active += active
        self.barrier_relaxed += relaxed
        self.last_barrier = (active, relaxed, s)
        self._s_prev = s
        return QpResult(x[:n].copy(), res.status, res.iterations, res.solve_time_s)

    def _result(self, res: QpResult, window: tuple[float, float] | None, v: float, lf: float, lg: float,
                jy: FloatArray, by: float, u_ankle: float, yd: float, yd_dot: float) -> ControllerOutput:
        """The tick's output from the solver's result (both update paths)."""
        bound = -self._rate * v
        if res.x is None:
            return self._fail(res.status, f"QP {res.status.name.lower()} ({self.backend.name})",
                              clf_v=v, clf_bound=bound, solve_time_s=res.solve_time_s)
        x = res.x
        if window is not None:  # the solver's tolerance on the bound, removed
            low, high = window
            x[U] = low if x[U] < low else high if x[U] > high else x[U]
        self.x_prev[:] = x
        self.last_x = x
        xs = x.tolist()
        u = xs[U]
        if self._estimate:
            self._u_prev[0], self._u_prev[1] = u, u_ankle
        ydd = float(np.dot(jy, x[:NQ])) + by  # the regulated output's acceleration
        if self._blend_acc:
            self._blend.achieved(ydd)
        vdot = lf + lg * ydd
        return ControllerOutput({"knee": u}, clf_v=v, clf_vdot=vdot, clf_bound=bound,
                                delta=xs[DELTA], qp_status=res.status,
                                qp_iterations=res.iterations, solve_time_s=res.solve_time_s,
                                desired_rad={"knee": yd}, desired_vel_rad_s={"knee": yd_dot})

    def _update_fused(self, inputs: ControlInputs, state: EstimatedState, model: DeviceModel,
                      stance: bool) -> ControllerOutput:
        """:meth:`update` after the model terms with the compiled tick (``_kernels.qp_tick``)
        doing ``_contact``, ``_forces``' bounds, ``_assemble`` and the solver's preparation;
        the same order of the Python parts (forces checked before the output's blend moves)."""
        if self._sensed:
            f0, f1, f2, g1, g2 = self._measured(state)
            if not (isfinite(f0) and isfinite(f1) and isfinite(f2) and isfinite(g1) and isfinite(g2)):
                return self._fail(QpStatus.NOT_APPLICABLE, "measured forces missing")
            self.last_ff[:] = state.socket_wrench
        else:
            g1 = g2 = 0.0
            if self._estimate:
                self.last_ff[:] = self._estimate_ff(inputs, model)
            f0, f1, f2 = self.last_ff.tolist()
        y, ydot, yd, yd_dot, jy, by = self._output(state, model, stance)
        nu = -self.kp * y - self.kd * ydot
        v, lf, lg = self.scalar.terms(y, ydot)
        u_ankle = float(inputs.known_torques_nm.get("ankle", 0.0))
        # this tick's torque box, decided before the kernel: it also sets the box's sense
        window = self._window(inputs)
        u_lo, u_hi = (-self.u_max, self.u_max) if window is None else window
        a, bu, bl, sense = self._daqp
        qp = (self._ws, a, bu, bl, sense, model.H, model.Jdot_h_qd, state.q, state.qd,
              1.0 if stance else 0.0, by, nu, u_ankle, f0, f1, f2, g1, g2)
        qp_tick(*qp, u_lo, u_hi, v, lf, lg)
        backend = self.backend
        assert isinstance(backend, DaqpNative)
        res = backend.solve_prepared(self._h, self._f)
        if res.x is None and window is not None:
            # as update: a refused narrow window is solved again on the full box, then clamped
            # (the same problem written again with the full box: x_prev has not moved)
            self.window_retries += 1
            qp_tick(*qp, -self.u_max, self.u_max, v, lf, lg)
            res = backend.solve_prepared(self._h, self._f)
        return self._result(res, window, v, lf, lg, jy, by, u_ankle, yd, yd_dot)


    def _update_fused_output(self, inputs: ControlInputs, state: EstimatedState, model: DeviceModel,
                             stance: bool) -> ControllerOutput:
        """:meth:`_update_fused` with ``_output``, ``nu`` and the CLF terms inside the compiled
        call too (``_kernels.ctrl_tick``; the switch blend off), in the same order: forces
        checked first, the window before the kernel."""
        if self._sensed:
            sw = state.socket_wrench
            f0, f1, f2 = sw.tolist()  # (_measured, inline)
            _, g1, g2 = state.ground.tolist()
            if not (isfinite(f0) and isfinite(f1) and isfinite(f2) and isfinite(g1) and isfinite(g2)):
                return self._fail(QpStatus.NOT_APPLICABLE, "measured forces missing")
            self.last_ff[:] = sw  # F_f for the kernel (the workspace's O_FF)
        else:
            g1 = g2 = 0.0
            if self._estimate:
                self.last_ff[:] = self._estimate_ff(inputs, model)
        u_ankle = float(inputs.known_torques_nm.get("ankle", 0.0))
        # _window without its writes of the box: the kernel writes [u_lo, u_hi]
        limits, u_max, window = self.limits, self.u_max, None
        if limits is not None:
            applied = inputs.applied_nm.get("knee")
            if applied is not None:
                of_limits, of_u_max, window_of = self._window_of
                if window_of is None or of_limits is not limits or of_u_max != u_max:
                    window_of = limits.window_within(u_max)
                    self._window_of = (limits, u_max, window_of)
                window = window_of(applied)  # = limits.torque_window(applied, u_max), bit for bit
        u_lo, u_hi = (-u_max, u_max) if window is None else window
        a, bu, bl, sense = self._daqp
        q, qd = state.q, state.qd
        # _native_vector(q) and _native_vector(qd), written out (two Python calls less per tick)
        if not (q.shape == _Q_SHAPE and q.dtype is _F64 and q.strides == _X_STRIDES
                and qd.shape == _Q_SHAPE and qd.dtype is _F64 and qd.strides == _X_STRIDES):
            # another estimator's arrays: copied; a wrong shape refused here, because
            # model.compute broadcasts (1,) and () and the kernel does not check bounds
            q, qd = np.ascontiguousarray(q, dtype=np.float64), np.ascontiguousarray(qd, dtype=np.float64)
            if q.shape != _Q_SHAPE or qd.shape != _Q_SHAPE:
                raise ValueError(f"state q / qd have shapes {q.shape} / {qd.shape}, the model needs {_Q_SHAPE}")
        tick = ctrl_tick_entry
        qp = (self._ws, a, bu, bl, sense, model.H, model.Jdot_h_qd, q, qd,
              1.0 if stance else 0.0, state.phase, state.non_stance_duration_s, u_ankle, g1, g2)
        tick(*qp, u_lo, u_hi)
        backend = self.backend
        assert isinstance(backend, DaqpNative)
        res = backend.solve_prepared(self._h, self._f)
        if res.x is None and window is not None:
            # as update: a refused narrow window is solved again on the full box, then clamped
            # (the same tick written again with the full box: x_prev has not moved)
            self.window_retries += 1
            tick(*qp, -self.u_max, self.u_max)
            res = backend.solve_prepared(self._h, self._f)
        _y, _yd, yd, yd_dot, by, v, lf, lg = self._ws_out.tolist()
        x = res.x
        if x is None or x.shape != _X_SHAPE or x.dtype is not _F64 or x.strides != _X_STRIDES:
            return self._result(res, window, v, lf, lg, self._jy, by, u_ankle, yd, yd_dot)
        bound = -self._rate * v
        # _result's work (the switch blend is off here): clamp, x_prev, Vdot
        if window is None:
            vdot = post_tick_entry(self._ws, x, 0.0, 0.0, 0.0, by, lf, lg)
        else:
            vdot = post_tick_entry(self._ws, x, 1.0, window[0], window[1], by, lf, lg)
        self.last_x = x
        xs = x.tolist()
        u = xs[U]
        if self._estimate:
            self._u_prev[0], self._u_prev[1] = u, u_ankle
        # positional (keywords cost ~1 us more here; the order is pinned by
        # tests/plugins/test_id_clf_qp_kernel.py::test_outputs_built_positionally)
        return ControllerOutput({"knee": u}, v, vdot, bound, xs[DELTA], res.status, res.iterations,
                                res.solve_time_s, {"knee": yd}, {"knee": yd_dot})


class IdClfQpNoSensor(IdClfQp):
    """No-sensor ID-CLF-QP: holonomic ground wrench, F_f = 0."""

    needs: ClassVar[frozenset[str]] = frozenset({"joints", "imu"})
    force_source: ClassVar[ForceSource] = "holonomic_zero"


class IdClfQpForceEstimate(IdClfQp):
    """Force-estimating ID-CLF-QP: holonomic ground wrench, F_f moving-average estimate."""

    needs: ClassVar[frozenset[str]] = frozenset({"joints", "imu"})
    force_source: ClassVar[ForceSource] = "holonomic_estimate"


__all__ = ["IdClfQp", "IdClfQpConfig", "IdClfQpForceEstimate", "IdClfQpNoSensor"]
