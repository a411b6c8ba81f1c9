"""The safety layer below every controller.

Per tick, after the controllers: e-stop latch (zero torque or damping, cleared
only by an explicit reset), drives-lost cut-off, non-finite guard, joint-limit
guard, torque saturation and rate limit. Before the controllers it classifies
the sensor inputs (stale / faulted) so the manager can fall back within the
same tick. Every action is a flag in the tick record and, on its rising edge,
an event.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from framework.config.device import DeviceSpec
from framework.config.models import HalConfig, SafetyConfig
from framework.signals import Health, SampleMeta, SensorFrame


class SafetyFlag(enum.IntFlag):
    NONE = 0
    TORQUE_SATURATED = 1
    RATE_LIMITED = 2
    JOINT_LIMIT = 4
    STALE_INPUT = 8
    FALLBACK = 16
    ESTOP = 32
    CONTROLLER_FAILED = 64
    OVERRUN = 128
    DRIVES_LOST = 256
    NON_FINITE = 512
    FAULTED_INPUT = 1024


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    t: float
    kind: str
    detail: str
    source: str = "safety"

    def as_dict(self) -> dict[str, object]:
        return {"t": self.t, "kind": self.kind, "detail": self.detail, "source": self.source}


@dataclass(frozen=True, slots=True)
class InputStatus:
    """Which inputs are unusable this tick, with reasons."""

    stale: frozenset[str]
    faulted: frozenset[str]
    reasons: dict[str, str] = field(default_factory=dict)

    @property
    def unusable(self) -> frozenset[str]:
        return self.stale | self.faulted


def _classify(meta: SampleMeta | None, now_s: float, stale_after_s: float) -> tuple[str, str]:
    if meta is None:
        return "stale", "no sample"
    if meta.health is Health.FAULT:
        return "faulted", meta.reason or "device fault"
    age = now_s - meta.t_sample_s
    if meta.health is Health.STALE or age > stale_after_s:
        return "stale", meta.reason or f"sample {age * 1e3:.1f} ms old"
    return "ok", ""


class SafetyLayer:
    def __init__(self, config: SafetyConfig, hal: HalConfig, device: DeviceSpec,
                 joint_names: tuple[str, ...], rate_hz: float,
                 present_inputs: frozenset[str] = frozenset({"joints", "load_cell", "insole", "imu"})) -> None:
        self.config = config
        self.present_inputs = present_inputs
        self.stale_after = dict(hal.stale_after_s)
        self.joint_names = joint_names
        self.dt = 1.0 / rate_hz
        specs = {"knee": device.joints.knee, "ankle": device.joints.ankle}
        self.torque_limit = {j: specs[j].torque_limit_nm * config.torque_limit_scale for j in joint_names}
        self.position_min = {j: specs[j].position_min_rad + config.joint_limit_margin_rad for j in joint_names}
        self.position_max = {j: specs[j].position_max_rad - config.joint_limit_margin_rad for j in joint_names}
        # slew limit: configured, or peak torque over the rise time (binds: 96 N m / 50 ms)
        self.rate_limit = {j: config.torque_rate_limit_nm_s or self.torque_limit[j] / config.torque_rise_time_s
                           for j in joint_names}
        # after an e-stop reset, a fallback switch or drives coming back, torque moves at
        # most at peak / restart_ramp_s until the ramp time has passed
        self.gentle_rate = {j: self.torque_limit[j] / config.restart_ramp_s if config.restart_ramp_s > 0
                            else math.inf for j in joint_names}
        self.gentle_until_s = -math.inf
        self.previous = dict.fromkeys(joint_names, 0.0)
        self.estopped = False
        self.estop_reason = ""
        self._last_flags = SafetyFlag.NONE
        self._pending: list[SafetyEvent] = []

    # ----- inputs -------------------------------------------------------
    def check_inputs(self, frame: SensorFrame) -> InputStatus:
        now = frame.t_s
        stale: set[str] = set()
        faulted: set[str] = set()
        reasons: dict[str, str] = {}
        metas: dict[str, SampleMeta | None] = {
            "load_cell": frame.load_cell.meta if frame.load_cell else None,
            "insole": frame.insole.meta if frame.insole else None,
            "imu": frame.imu.meta if frame.imu else None,
        }
        for joint in self.joint_names:
            state = frame.joints.get(joint)
            verdict, why = _classify(state.meta if state else None, now, self.stale_after.get("joints", 0.02))
            if verdict == "ok" and state is not None and not (
                    math.isfinite(state.position_rad) and math.isfinite(state.velocity_rad_s)):
                verdict, why = "faulted", "non-finite position or velocity"
            if verdict != "ok":
                (stale if verdict == "stale" else faulted).add("joints")
                reasons["joints"] = f"{joint}: {why}"
        for name, meta in metas.items():
            if name not in self.present_inputs:
                continue
            verdict, why = _classify(meta, now, self.stale_after.get(name, 0.02))
            if verdict == "stale":
                stale.add(name)
                reasons[name] = why
            elif verdict == "faulted":
                faulted.add(name)
                reasons[name] = why
        return InputStatus(frozenset(stale), frozenset(faulted), reasons)

    # ----- e-stop -------------------------------------------------------
    def estop(self, t: float, reason: str, source: str) -> None:
        if not self.estopped:
            self._pending.append(SafetyEvent(t, "estop", reason, source))
        self.estopped = True
        self.estop_reason = reason

    def reset(self, t: float, source: str) -> bool:
        if not self.estopped:
            return False
        self.estopped = False
        self.estop_reason = ""
        self.gentle_until_s = t + self.config.restart_ramp_s
        self._pending.append(SafetyEvent(t, "estop_reset", "e-stop cleared by explicit reset", source))
        return True

    # ----- output -------------------------------------------------------
    def apply(self, t: float, requested: dict[str, float], frame: SensorFrame,
              inputs: InputStatus, extra_flags: SafetyFlag = SafetyFlag.NONE) -> tuple[dict[str, float], bool, SafetyFlag]:
        """Return (torques to write, drives enabled, flags)."""
        flags = extra_flags
        if inputs.stale:
            flags |= SafetyFlag.STALE_INPUT
        if inputs.faulted:
            flags |= SafetyFlag.FAULTED_INPUT
        enabled = True
        out: dict[str, float] = {}
        drives_lost = "joints" in inputs.unusable
        changed = (flags ^ self._last_flags) & SafetyFlag.FALLBACK
        recovered = self._last_flags & SafetyFlag.DRIVES_LOST and not drives_lost
        if changed or recovered:
            self.gentle_until_s = t + self.config.restart_ramp_s
        gentle = t < self.gentle_until_s
        for joint in self.joint_names:
            tau = requested.get(joint, 0.0)
            state = frame.joints.get(joint)
            if not math.isfinite(tau):
                flags |= SafetyFlag.NON_FINITE
                tau = 0.0
            if self.estopped:
                flags |= SafetyFlag.ESTOP
                damping = self.config.estop_mode == "damping" and state is not None and not drives_lost
                tau = -self.config.estop_damping_nm_s_rad * state.velocity_rad_s if damping and state else 0.0
            elif state is not None:
                tau, hit = self._joint_limit_guard(joint, tau, state.position_rad)
                if hit:
                    flags |= SafetyFlag.JOINT_LIMIT
            limit = self.torque_limit[joint]
            if abs(tau) > limit:
                tau = math.copysign(limit, tau)
                flags |= SafetyFlag.TORQUE_SATURATED
            rate = min(self.rate_limit[joint], self.gentle_rate[joint]) if gentle else self.rate_limit[joint]
            step = rate * self.dt
            previous = self.previous[joint]
            if not self.estopped and abs(tau - previous) > step:
                tau = previous + math.copysign(step, tau - previous)
                flags |= SafetyFlag.RATE_LIMITED
            if drives_lost:
                tau = 0.0
            if not math.isfinite(tau):  # checked last: nothing above may pass a NaN to a drive
                flags |= SafetyFlag.NON_FINITE
                tau = 0.0
            out[joint] = tau
            self.previous[joint] = tau
        if drives_lost:
            flags |= SafetyFlag.DRIVES_LOST
            enabled = False
        self._edge_events(t, flags, inputs)
        return out, enabled, flags

    def _joint_limit_guard(self, joint: str, tau: float, q: float) -> tuple[float, bool]:
        """Beyond the soft limit: remove torque into the limit, add a restoring spring."""
        k = self.config.joint_limit_stiffness_nm_rad
        if q > self.position_max[joint]:
            return min(tau, 0.0) - k * (q - self.position_max[joint]), True
        if q < self.position_min[joint]:
            return max(tau, 0.0) + k * (self.position_min[joint] - q), True
        return tau, False

    def _edge_events(self, t: float, flags: SafetyFlag, inputs: InputStatus) -> None:
        rising = flags & ~self._last_flags
        names = {
            SafetyFlag.TORQUE_SATURATED: "torque_saturated", SafetyFlag.RATE_LIMITED: "rate_limited",
            SafetyFlag.JOINT_LIMIT: "joint_limit", SafetyFlag.DRIVES_LOST: "drives_lost",
            SafetyFlag.NON_FINITE: "non_finite_torque",
            SafetyFlag.STALE_INPUT: "stale_input", SafetyFlag.FAULTED_INPUT: "faulted_input",
        }
        for flag, kind in names.items():
            if rising & flag:
                detail = ""
                if flag is SafetyFlag.STALE_INPUT:
                    detail = "; ".join(f"{k}: {inputs.reasons.get(k, '')}" for k in sorted(inputs.stale))
                elif flag is SafetyFlag.FAULTED_INPUT:
                    detail = "; ".join(f"{k}: {inputs.reasons.get(k, '')}" for k in sorted(inputs.faulted))
                elif flag is SafetyFlag.DRIVES_LOST:
                    detail = "joint feedback lost: zero torque, drives disabled"
                self._pending.append(SafetyEvent(t, kind, detail))
        cleared = self._last_flags & ~flags
        for flag in (SafetyFlag.STALE_INPUT, SafetyFlag.FAULTED_INPUT, SafetyFlag.DRIVES_LOST):
            if cleared & flag:
                self._pending.append(SafetyEvent(t, names[flag] + "_cleared", "input recovered"))
        self._last_flags = flags

    def drain_events(self) -> list[SafetyEvent]:
        events, self._pending = self._pending, []
        return events
