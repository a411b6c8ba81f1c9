"""``ankle_setpoint_pd``: the paper's ankle controller, a PD whose set-point
varies with domain and phase.

The set-point is the gait file's ankle curve for the current domain at the
current phase (plus a per-domain offset); no velocity feed-forward (a set-point
controller, not a trajectory tracker), per-domain gains.
"""

from __future__ import annotations

import math
from typing import ClassVar

from framework.config.base import StrictModel, bounded
from framework.controller import ControlInputs, Controller, ControllerContext
from framework.gait import Gait
from framework.model import ANKLE_INDEX
from framework.signals import ControllerOutput, Domain
from plugins.trajectory_pd import gait_from_context


class AnkleSetpointPDConfig(StrictModel):
    kp_stance_nm_rad: float = bounded(250.0, ge=0.0, le=3000.0)
    kd_stance_nm_s_rad: float = bounded(6.0, ge=0.0, le=200.0)
    kp_swing_nm_rad: float = bounded(40.0, ge=0.0, le=3000.0)
    kd_swing_nm_s_rad: float = bounded(1.5, ge=0.0, le=200.0)
    offset_stance_rad: float = bounded(0.0, ge=-0.3, le=0.3)
    offset_swing_rad: float = bounded(0.0, ge=-0.3, le=0.3)


class AnkleSetpointPD(Controller):
    Config: ClassVar[type[StrictModel]] = AnkleSetpointPDConfig
    needs: ClassVar[frozenset[str]] = frozenset({"joints"})

    def __init__(self, config: StrictModel, slot: str) -> None:
        super().__init__(config, slot)
        assert isinstance(config, AnkleSetpointPDConfig)
        self.params: AnkleSetpointPDConfig = config
        self.gait: Gait | None = None

    def commanded_joints(self) -> tuple[str, ...]:
        return ("ankle",)

    def configure(self, context: ControllerContext) -> None:
        self.gait = gait_from_context(context, "ankle_setpoint_pd")

    def setpoint(self, domain: Domain, tau: float) -> float:
        assert self.gait is not None
        p = self.params
        offset = p.offset_stance_rad if domain == Domain.STANCE else p.offset_swing_rad
        return self.gait.curve(domain, "ankle").value(tau) + offset

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        st = inputs.state
        if self.gait is None or not st.valid:
            return ControllerOutput({"ankle": math.nan}, ok=False,
                                    reason="not configured" if self.gait is None else st.reason)
        p = self.params
        stance = st.domain == Domain.STANCE
        kp = p.kp_stance_nm_rad if stance else p.kp_swing_nm_rad
        kd = p.kd_stance_nm_s_rad if stance else p.kd_swing_nm_s_rad
        target = self.setpoint(st.domain, st.phase)
        tau = kp * (target - float(st.q[ANKLE_INDEX])) - kd * float(st.qd[ANKLE_INDEX])
        return ControllerOutput({"ankle": tau}, desired_rad={"ankle": target},
                                desired_vel_rad_s={"ankle": 0.0})
