"""``pd``: the traditional PD baseline on the gait's desired trajectory of one joint.

tau = kp (y_d(tau) - q) + kd (yd_dot - qd) with per-domain gains. The desired
velocity uses the phase rate measured from consecutive ticks (low-passed), so
the controller needs no model.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import ClassVar

from pydantic import Field

from framework.config.base import StrictModel, bounded
from framework.controller import ControlInputs, Controller, ControllerContext
from framework.gait import Gait, load_gait, resolve_gait_path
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

    def commanded_joints(self) -> tuple[str, ...]:
        return (self.joint,)

    def configure(self, context: ControllerContext) -> None:
        self.gait = gait_from_context(context, "pd")

    def activate(self, state: EstimatedState) -> None:
        self.phase_rate.reset()

    def gains(self, domain: Domain) -> tuple[float, float]:
        p = self.config
        if domain == Domain.STANCE:
            return p.kp_stance_nm_rad, p.kd_stance_nm_s_rad
        return p.kp_swing_nm_rad, p.kd_swing_nm_s_rad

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
        return ControllerOutput({self.joint: tau}, desired_rad={self.joint: yd},
                                desired_vel_rad_s={self.joint: yd_dot})
