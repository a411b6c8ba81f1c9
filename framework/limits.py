"""The run's joint limits: one set, shared by the safety layer and the controllers.

The safety layer enforces these limits on every command (framework/safety.py); the
controllers get the same numbers at ``configure`` (``ControllerContext.limits``) and the
torques written last tick with every update (``ControlInputs.applied_nm``), so that they can
plan within them. A controller that does never makes the safety layer act in normal
walking, and a safety action then means something was outside the plan
(docs/decisions/walking.md, "Consistent limits: one set of limits").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from framework.config.device import DeviceSpec
from framework.config.models import SafetyConfig

#: A clamp that moves a command by no more than this is a solver's tolerance on a bound the
#: controller respected, not a safety action (far below any drive's torque resolution).
ACTION_TOLERANCE_NM = 1e-9


@dataclass(frozen=True, slots=True)
class JointLimits:
    """One joint's limits exactly as the safety layer applies them."""

    torque_nm: float  # peak torque (device peak x safety.torque_limit_scale)
    rate_nm_s: float  # slew limit
    step_nm: float  # slew per tick at the loop rate: rate_nm_s x (1 / rate_hz)
    position_min_rad: float  # soft limits: the device range less the guard's margin
    position_max_rad: float

    def torque_window(self, applied_nm: float | None, peak_nm: float | None = None) -> tuple[float, float]:
        """Torques reachable this tick from the torque written last tick (``applied_nm``; None or
        not finite: the full box), within the peak or the controller's own smaller ``peak_nm``.
        The safety layer passes any torque in this window unchanged (with no joint-limit guard
        active)."""
        peak = self.torque_nm if peak_nm is None else min(self.torque_nm, peak_nm)
        if applied_nm is None or not math.isfinite(applied_nm):
            return -peak, peak
        low = max(-peak, applied_nm - self.step_nm)
        high = min(peak, applied_nm + self.step_nm)
        if low > high:  # last tick's torque is beyond ``peak_nm``: one slew step toward it
            low = high = applied_nm - self.step_nm if applied_nm > peak else applied_nm + self.step_nm
        return low, high

    def window_within(self, peak_nm: float | None = None) -> Callable[[float | None], tuple[float, float]]:
        """:meth:`torque_window` with ``peak_nm`` fixed: ``window_within(p)(a) == torque_window(a, p)``
        bit for bit, for a controller's per-tick call (the peak and the step bound once; the
        same comparisons as ``max`` / ``min``, which return their first argument on a tie)."""
        peak = self.torque_nm if peak_nm is None else min(self.torque_nm, peak_nm)
        neg, step = -peak, self.step_nm

        def window(applied_nm: float | None, _isfinite: Callable[[float], bool] = math.isfinite
                   ) -> tuple[float, float]:
            if applied_nm is None or not _isfinite(applied_nm):
                return neg, peak
            low = applied_nm - step
            high = applied_nm + step
            low = low if low > neg else neg  # max(-peak, low)
            high = high if high < peak else peak  # min(peak, high)
            if low > high:  # as torque_window: beyond the peak, one slew step toward it
                low = high = applied_nm - step if applied_nm > peak else applied_nm + step
            return low, high

        return window

    def shape(self, torque_nm: float, applied_nm: float | None, peak_nm: float | None = None) -> float:
        """``torque_nm`` clamped into :meth:`torque_window` (a non-finite torque passes through:
        the manager's fallback deals with it)."""
        if not math.isfinite(torque_nm):
            return torque_nm
        low, high = self.torque_window(applied_nm, peak_nm)
        return low if torque_nm < low else high if torque_nm > high else torque_nm


def joint_limits(config: SafetyConfig, device: DeviceSpec, joint_names: tuple[str, ...],
                 rate_hz: float) -> dict[str, JointLimits]:
    """The limits of ``joint_names`` for a loop at ``rate_hz``: the slew is
    ``safety.torque_rate_limit_nm_s`` or the peak torque over ``safety.torque_rise_time_s``."""
    specs = {"knee": device.joints.knee, "ankle": device.joints.ankle}
    out = {}
    for joint in joint_names:
        spec = specs[joint]
        peak = spec.torque_limit_nm * config.torque_limit_scale
        rate = config.torque_rate_limit_nm_s or peak / config.torque_rise_time_s
        out[joint] = JointLimits(peak, rate, rate * (1.0 / rate_hz),
                                 spec.position_min_rad + config.joint_limit_margin_rad,
                                 spec.position_max_rad - config.joint_limit_margin_rad)
    return out


__all__ = ["ACTION_TOLERANCE_NM", "JointLimits", "joint_limits"]
