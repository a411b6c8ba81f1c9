"""``ankle_setpoint_pd``: the paper's ankle controller, a PD whose set-point
varies with domain and phase.

The set-point is the gait file's ankle curve for the current domain at the
current phase (plus a per-domain offset); no velocity feed-forward (a set-point
controller, not a trajectory tracker), per-domain gains.

Gains default to a critically damped second-order response of the ankle's own
inertia (reflected rotor inertia plus the foot about the ankle axis, from the
device file) at a per-domain bandwidth: kp = J w^2, kd = 2 J w. The previous
fixed swing gains (kp 40, kd 1.5 on J = 0.38 kg m^2) were damped at zeta 0.19:
the foot overshot to 68 deg toe-down in swing and the toe scuffed at mid-swing.
"""

from __future__ import annotations

import math
from typing import ClassVar

from pydantic import Field

from framework.config.base import StrictModel, bounded
from framework.config.device import DeviceSpec
from framework.controller import ControlInputs, Controller, ControllerContext
from framework.gait import Gait
from framework.model import ANKLE_INDEX
from framework.signals import ControllerOutput, Domain
from plugins.trajectory_pd import gait_from_context


class AnkleSetpointPDConfig(StrictModel):
    bandwidth_stance_rad_s: float = bounded(25.0, ge=1.0, le=200.0,
                                            description="default stance gains: critically damped at this rate")
    bandwidth_swing_rad_s: float = bounded(20.0, ge=1.0, le=200.0,
                                           description="default swing gains: critically damped at this rate")
    kp_stance_nm_rad: float | None = Field(None, ge=0.0, le=3000.0, description="None: J w^2")
    kd_stance_nm_s_rad: float | None = Field(None, ge=0.0, le=200.0, description="None: 2 J w")
    kp_swing_nm_rad: float | None = Field(None, ge=0.0, le=3000.0, description="None: J w^2")
    kd_swing_nm_s_rad: float | None = Field(None, ge=0.0, le=200.0, description="None: 2 J w")
    offset_stance_rad: float = bounded(0.0, ge=-0.3, le=0.3)
    offset_swing_rad: float = bounded(0.0, ge=-0.3, le=0.3)


class AnkleSetpointPD(Controller[AnkleSetpointPDConfig]):
    Config: ClassVar[type[StrictModel]] = AnkleSetpointPDConfig
    needs: ClassVar[frozenset[str]] = frozenset({"joints"})

    def __init__(self, config: AnkleSetpointPDConfig, slot: str) -> None:
        super().__init__(config, slot)
        self.gait: Gait | None = None
        self.gains_stance = (0.0, 0.0)
        self.gains_swing = (0.0, 0.0)

    def commanded_joints(self) -> tuple[str, ...]:
        return ("ankle",)

    def configure(self, context: ControllerContext) -> None:
        self.gait = gait_from_context(context, "ankle_setpoint_pd")
        j = ankle_inertia(context.device)
        p = self.config
        self.gains_stance = _gains(j, p.bandwidth_stance_rad_s, p.kp_stance_nm_rad, p.kd_stance_nm_s_rad)
        self.gains_swing = _gains(j, p.bandwidth_swing_rad_s, p.kp_swing_nm_rad, p.kd_swing_nm_s_rad)

    def setpoint(self, domain: Domain, tau: float) -> float:
        assert self.gait is not None
        p = self.config
        offset = p.offset_stance_rad if domain == Domain.STANCE else p.offset_swing_rad
        return self.gait.curve(domain, "ankle").value(tau) + offset

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        st = inputs.state
        if self.gait is None or not st.valid:
            return ControllerOutput({"ankle": math.nan}, ok=False,
                                    reason="not configured" if self.gait is None else st.reason)
        kp, kd = self.gains_stance if st.domain == Domain.STANCE else self.gains_swing
        target = self.setpoint(st.domain, st.phase)
        tau = kp * (target - float(st.q[ANKLE_INDEX])) - kd * float(st.qd[ANKLE_INDEX])
        return ControllerOutput({"ankle": tau}, desired_rad={"ankle": target},
                                desired_vel_rad_s={"ankle": 0.0})


def ankle_inertia(device: DeviceSpec) -> float:
    """Pitch inertia the ankle drive moves: reflected rotor inertia plus the foot about the axis."""
    foot = device.links.foot
    cx, cz = foot.com_m
    return device.joints.ankle.reflected_inertia_kgm2 + foot.inertia_kgm2 + foot.mass_kg * (cx * cx + cz * cz)


def _gains(j: float, w: float, kp: float | None, kd: float | None) -> tuple[float, float]:
    return (j * w * w if kp is None else kp), (2.0 * j * w if kd is None else kd)
