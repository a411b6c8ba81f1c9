"""``pd``: the traditional PD baseline on the gait's desired trajectory of one joint.

tau = kp (y_d(tau) - q) + kd (yd_dot - qd) with per-domain gains. The desired
velocity uses the phase rate measured from consecutive ticks (low-passed), so
the controller needs no model.

Gains (``gain_source``): ``explicit`` takes the four numbers as given (a tuned PD);
``epsilon`` matches the ID-CLF-QPs' output dynamics: the eps-scaled CARE gains
(Kp = K1 / eps^2, Kd = K2 / eps, the same as the QPs' nu_pd) times the device's
effective knee inertia in each domain, I_eff = 1 / (e_k^T M^-1 e_k) with M^-1 the
model's mobility under that domain's constraint (foot held in stance, free in
non-stance: what the QPs' models assume), evaluated at the gait's mid-domain pose.
A QP that cancels the dynamics has closed-loop stiffness I_eff Kp about its
reference; the matched PD has the same (docs/decisions/control.md).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field

from framework.clf import ResClf
from framework.config.base import StrictModel, bounded
from framework.config.device import DeviceSpec
from framework.controller import ControlInputs, Controller, ControllerContext
from framework.gait import Gait, load_gait, resolve_gait_path
from framework.limits import JointLimits
from framework.signals import SUBSYSTEM_COORDINATES, ControllerOutput, Domain, EstimatedState


def gait_from_context(context: ControllerContext, who: str) -> Gait:
    if context.gait_file is None:
        raise ValueError(f"{who} needs a gait file (run config 'gait:')")
    return load_gait(resolve_gait_path(context.gait_file, context.base_dir or Path.cwd()))


class PhaseRate:
    """d tau / dt from consecutive phases within a domain, first-order low-pass."""

    def __init__(self, cutoff_hz: float = 10.0) -> None:
        self.cutoff_hz = cutoff_hz
        self.reset()

    def reset(self) -> None:
        self.rate = 0.0
        self._prev: tuple[Domain, float, float] | None = None

    def update(self, domain: Domain, tau: float, t: float) -> float:
        prev = self._prev
        self._prev = (domain, tau, t)
        if prev is None or prev[0] != domain or t <= prev[2]:
            return self.rate
        raw = (tau - prev[1]) / (t - prev[2])
        a = 1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * (t - prev[2]))
        self.rate += a * (raw - self.rate)
        return self.rate


class TrajectoryPDConfig(StrictModel):
    joint: str | None = Field(None, description="joint commanded; default: the slot's name")
    kp_stance_nm_rad: float = bounded(150.0, ge=0.0, le=3000.0)
    kd_stance_nm_s_rad: float = bounded(5.0, ge=0.0, le=200.0)
    kp_swing_nm_rad: float = bounded(60.0, ge=0.0, le=3000.0)
    kd_swing_nm_s_rad: float = bounded(2.0, ge=0.0, le=200.0)
    use_desired_velocity: bool = True
    plan_within_limits: bool = Field(True, description=(
        "saturate the command to this tick's window of the safety layer's limits (peak, and the slew "
        "from the torque written last tick; framework/limits.py), as an actuator-limited PD does"))
    gain_source: Literal["explicit", "epsilon"] = Field(
        "explicit", description="explicit: the four gains above; epsilon: matched to the ID-CLF-QPs' "
        "output dynamics through the effective knee inertia per domain")
    epsilon: float = bounded(0.1, ge=0.01, le=0.99, description="output-dynamics spec (gain_source: epsilon)")
    q_diag: tuple[float, float] = Field((1.0, 1.0), description="CARE weight Q (gain_source: epsilon)")


def effective_knee_inertia(device: DeviceSpec, gait: Gait, domain: Domain, tau: float = 0.5) -> float:
    """1 / (e_k^T M^-1 e_k) at the gait's desired pose: the inertia the knee torque sees,
    with the reflected rotor inertia, the foot held on the ground in stance (sole point
    fixed) and the leg free in non-stance (the QPs' model with F_f given)."""
    from framework.model import KNEE_INDEX, DeviceModel

    model = DeviceModel(device, include_armature=True)
    knee = gait.desired(domain, "knee", tau)[0]
    ankle = gait.desired(domain, "ankle", tau)[0]
    pitch = ankle - knee if domain == Domain.STANCE else 0.0  # foot flat in stance
    q = np.array([0.0, 0.0, pitch, knee, ankle])
    model.compute(q, np.zeros(5))
    m_inv = np.linalg.inv(model.D)
    if domain == Domain.STANCE:
        j = model.J_h
        m_inv = m_inv - m_inv @ j.T @ np.linalg.solve(j @ m_inv @ j.T, j @ m_inv)
    return float(1.0 / m_inv[KNEE_INDEX, KNEE_INDEX])


def matched_gains(device: DeviceSpec, gait: Gait, epsilon: float,
                  q_diag: tuple[float, float] = (1.0, 1.0)) -> dict[Domain, tuple[float, float]]:
    """Per domain (kp N m/rad, kd N m s/rad) = I_eff x (CARE Kp, Kd) at ``epsilon``."""
    kp, kd = ResClf.build(np.diag(q_diag), epsilon).pd_gains()
    out = {}
    for domain in (Domain.STANCE, Domain.NON_STANCE):
        inertia = effective_knee_inertia(device, gait, domain)
        out[domain] = (inertia * float(kp[0, 0]), inertia * float(kd[0, 0]))
    return out


class TrajectoryPD(Controller[TrajectoryPDConfig]):
    """PD on the desired trajectory of ``joint`` from the gait file."""

    Config: ClassVar[type[StrictModel]] = TrajectoryPDConfig
    needs: ClassVar[frozenset[str]] = frozenset({"joints"})

    def __init__(self, config: TrajectoryPDConfig, slot: str) -> None:
        super().__init__(config, slot)
        self.joint = config.joint or slot
        if self.joint not in ("knee", "ankle"):
            raise ValueError(f"pd: unknown joint '{self.joint}' (knee or ankle)")
        self.index = SUBSYSTEM_COORDINATES.index(self.joint)
        self.gait: Gait | None = None
        self.phase_rate = PhaseRate()
        self.limits: JointLimits | None = None
        self._gains = {Domain.STANCE: (config.kp_stance_nm_rad, config.kd_stance_nm_s_rad),
                       Domain.NON_STANCE: (config.kp_swing_nm_rad, config.kd_swing_nm_s_rad)}

    @classmethod
    def uses_epsilon(cls, params: dict[str, Any]) -> bool:
        """Whether these params take the output-dynamics spec (an evaluation reports it)."""
        return params.get("gain_source", "explicit") == "epsilon"

    def commanded_joints(self) -> tuple[str, ...]:
        return (self.joint,)

    def configure(self, context: ControllerContext) -> None:
        self.gait = gait_from_context(context, "pd")
        p = self.config
        self.limits = context.limits.get(self.joint) if p.plan_within_limits else None
        if p.gain_source == "epsilon" and self.joint == "knee":
            self._gains = matched_gains(context.device, self.gait, p.epsilon, p.q_diag)
        elif p.gain_source == "epsilon":
            raise ValueError("pd: gain_source 'epsilon' is defined for the knee only")

    def activate(self, state: EstimatedState) -> None:
        self.phase_rate.reset()

    def gains(self, domain: Domain) -> tuple[float, float]:
        return self._gains[Domain.STANCE if domain == Domain.STANCE else Domain.NON_STANCE]

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        if self.gait is None:
            return ControllerOutput({self.joint: math.nan}, ok=False, reason="not configured")
        st = inputs.state
        if not st.valid:
            return ControllerOutput({self.joint: math.nan}, ok=False, reason=f"state invalid: {st.reason}")
        yd, dyd, _ = self.gait.desired(st.domain, self.joint, st.phase)
        rate = self.phase_rate.update(st.domain, st.phase, inputs.t_s)
        yd_dot = dyd * rate if self.config.use_desired_velocity else 0.0
        kp, kd = self.gains(st.domain)
        q, qd = float(st.q[self.index]), float(st.qd[self.index])
        tau = kp * (yd - q) + kd * (yd_dot - qd)
        if self.limits is not None:
            tau = self.limits.shape(tau, inputs.applied_nm.get(self.joint))
        return ControllerOutput({self.joint: tau}, desired_rad={self.joint: yd},
                                desired_vel_rad_s={self.joint: yd_dot})
