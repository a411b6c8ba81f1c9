"""Trivial controllers that make the loop run end to end: ``zero_torque`` and
a joint-space ``joint_pd`` (fixed set-point, or hold where activated).
With ``kp: 0`` the PD is a pure damper, a sensible fallback for a knee."""

from __future__ import annotations

import math
from typing import ClassVar

from pydantic import Field

from framework.config.base import StrictModel, bounded
from framework.controller import ControlInputs, Controller, ControllerContext
from framework.signals import (
    SUBSYSTEM_COORDINATES,
    ControllerOutput,
    EstimatedState,
    make_controller_output,
)


class JointSelection(StrictModel):
    joint: str | None = Field(None, description="joint commanded; default: the slot's name")


class ZeroTorqueConfig(JointSelection):
    pass


class ZeroTorque(Controller[ZeroTorqueConfig]):
    """Commands zero torque: the drive is transparent (backdriven)."""

    Config: ClassVar[type[StrictModel]] = ZeroTorqueConfig
    needs: ClassVar[frozenset[str]] = frozenset()

    def commanded_joints(self) -> tuple[str, ...]:
        joint = getattr(self.config, "joint", None)
        return (joint or self.slot,)

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        return ControllerOutput(dict.fromkeys(self.commanded_joints(), 0.0))


class JointPDConfig(JointSelection):
    kp_nm_rad: float = bounded(40.0, ge=0.0, le=2000.0, description="stiffness")
    kd_nm_s_rad: float = bounded(2.0, ge=0.0, le=100.0, description="damping")
    setpoint_rad: float | None = Field(None, description="fixed target; None = hold the position at activation")
    amplitude_rad: float = Field(0.0, ge=0.0, le=1.0, description="optional sine excursion (bench rig)")
    frequency_hz: float = Field(0.5, gt=0.0, le=10.0)


class JointPD(Controller[JointPDConfig]):
    """tau = kp (q* - q) - kd qd on one joint."""

    Config: ClassVar[type[StrictModel]] = JointPDConfig
    needs: ClassVar[frozenset[str]] = frozenset({"joints"})

    def __init__(self, config: JointPDConfig, slot: str) -> None:
        super().__init__(config, slot)
        self.joint = config.joint or slot
        if self.joint not in ("knee", "ankle"):
            raise ValueError(f"joint_pd: unknown joint '{self.joint}'")
        self.index = SUBSYSTEM_COORDINATES.index(self.joint)
        self.target = config.setpoint_rad if config.setpoint_rad is not None else 0.0
        # the gains read once (the config is never changed in place: new gains build a new
        # instance); the same values, so the same torques to the bit
        self._kp, self._kd, self._amplitude = config.kp_nm_rad, config.kd_nm_s_rad, config.amplitude_rad
        self._omega = 2.0 * math.pi * config.frequency_hz
        self._range = (-math.inf, math.inf)  # the joint's soft range, known from configure

    def commanded_joints(self) -> tuple[str, ...]:
        return (self.joint,)

    def configure(self, context: ControllerContext) -> None:
        # A target outside the joint's soft range asks the safety layer to fight this controller
        # every tick, and a set_params from outside could send one: refuse it by name instead.
        limits = context.limits.get(self.joint)
        if limits is not None:
            low, high = limits.position_min_rad, limits.position_max_rad
        else:
            spec = getattr(context.device.joints, self.joint)
            low, high = spec.position_min_rad, spec.position_max_rad
        self._range = (low, high)
        setpoint = self.config.setpoint_rad
        if setpoint is None:
            return
        amplitude = self.config.amplitude_rad
        if not (low <= setpoint - amplitude and setpoint + amplitude <= high):
            raise ValueError(f"joint_pd: setpoint_rad {setpoint:g} (amplitude_rad {amplitude:g}) leaves the "
                             f"{self.joint}'s soft range [{low:.3f}, {high:.3f}] rad")

    def activate(self, state: EstimatedState) -> None:
        if self.config.setpoint_rad is None:
            # hold where activated, but never a position beyond the soft range (a swap to this
            # controller while the joint is past its limit would hold it there)
            low, high = self._range
            self.target = min(max(float(state.q[self.index]), low), high)

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        state = inputs.state
        index = self.index
        q = float(state.q[index])
        qd = float(state.qd[index])
        omega, amplitude, t = self._omega, self._amplitude, inputs.t_s
        target = self.target + amplitude * math.sin(omega * t)
        target_vel = amplitude * omega * math.cos(omega * t)
        tau = self._kp * (target - q) + self._kd * (target_vel - qd)
        joint = self.joint
        # the maker: the same frozen output without the class call (framework/signals._maker)
        return make_controller_output({joint: tau}, desired_rad={joint: target}, desired_vel_rad_s={joint: target_vel})
