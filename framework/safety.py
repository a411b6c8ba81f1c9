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
from framework.limits import ACTION_TOLERANCE_NM, joint_limits
from framework.signals import Health, JointState, SampleMeta, SensorFrame, _fast_init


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


#: the flags as plain ints, for the per-tick arithmetic in SafetyLayer.apply
_TORQUE_SATURATED = int(SafetyFlag.TORQUE_SATURATED)
_RATE_LIMITED = int(SafetyFlag.RATE_LIMITED)
_JOINT_LIMIT = int(SafetyFlag.JOINT_LIMIT)
_STALE_INPUT = int(SafetyFlag.STALE_INPUT)
_FALLBACK = int(SafetyFlag.FALLBACK)
_ESTOP = int(SafetyFlag.ESTOP)
_DRIVES_LOST = int(SafetyFlag.DRIVES_LOST)
_NON_FINITE = int(SafetyFlag.NON_FINITE)
_FAULTED_INPUT = int(SafetyFlag.FAULTED_INPUT)

_OK = Health.OK
_TOL = ACTION_TOLERANCE_NM
#: SafetyFlag by value, built once per value seen (SafetyFlag(v) constructs through the
#: enum machinery, ~1 us; IntFlag caches its members, so this is the same object)
_FLAGS: dict[int, SafetyFlag] = {}
_NO_INPUTS: frozenset[str] = frozenset()

#: event kind of each flag's rising edge (and, with ``_cleared``, of an input flag's falling one)
_EDGE_NAMES: dict[SafetyFlag, str] = {
    SafetyFlag.TORQUE_SATURATED: "torque_saturated", SafetyFlag.RATE_LIMITED: "rate_limited",
    SafetyFlag.JOINT_LIMIT: "joint_limit", SafetyFlag.DRIVES_LOST: "drives_lost",
    SafetyFlag.NON_FINITE: "non_finite_torque",
    SafetyFlag.STALE_INPUT: "stale_input", SafetyFlag.FAULTED_INPUT: "faulted_input",
}


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    t: float
    kind: str
    detail: str
    source: str = "safety"
    ref: str = ""  # the command this event answers (a gain change's ``command_applied``), if any

    def as_dict(self) -> dict[str, object]:
        return {"t": self.t, "kind": self.kind, "detail": self.detail, "source": self.source}


@_fast_init  # built every tick: slot writes instead of object.__setattr__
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
        # the optional inputs this device set has, in the order they are classified
        self._optional_inputs = tuple(n for n in ("load_cell", "insole", "imu") if n in present_inputs)
        self.stale_after = dict(hal.stale_after_s)
        self.joint_names = joint_names
        self.dt = 1.0 / rate_hz
        #: the limits this layer enforces, the same objects the controllers plan with (framework/limits.py)
        self.limits = joint_limits(config, device, joint_names, rate_hz)
        self.torque_limit = {j: lim.torque_nm for j, lim in self.limits.items()}
        self.position_min = {j: lim.position_min_rad for j, lim in self.limits.items()}
        self.position_max = {j: lim.position_max_rad for j, lim in self.limits.items()}
        # slew limit: configured, or peak torque over the rise time (binds: 96 N m / 50 ms)
        self.rate_limit = {j: lim.rate_nm_s for j, lim in self.limits.items()}
        # after an e-stop reset, a fallback switch or drives coming back, torque moves at
        # most at peak / restart_ramp_s until the ramp time has passed
        self.gentle_rate = {j: self.torque_limit[j] / config.restart_ramp_s if config.restart_ramp_s > 0
                            else math.inf for j in joint_names}
        self.gentle_until_s = -math.inf
        self.previous = dict.fromkeys(joint_names, 0.0)
        self.estopped = False
        self.estop_reason = ""
        self._last_flags = SafetyFlag.NONE
        self._last_int = 0  # int(self._last_flags), kept beside it
        self._pending: list[SafetyEvent] = []
        # per joint, what apply needs, looked up once: the rate steps are the same products
        # ``rate * dt`` of the same rates (min of the two when the ramp is on) apply made per tick
        self._joint_consts = tuple(
            (j, self.torque_limit[j], self.limits[j].step_nm,
             min(self.rate_limit[j], self.gentle_rate[j]) * self.dt, self.position_min[j], self.position_max[j])
            for j in joint_names)
        self._stiffness = config.joint_limit_stiffness_nm_rad
        self._estop_damping = config.estop_mode == "damping"
        self._damping_gain = config.estop_damping_nm_s_rad
        self._joints_after = self.stale_after.get("joints", 0.02)
        self._checked_frame: SensorFrame | None = None  # the frame check_inputs saw last
        self._checked_joints: dict[str, JointState] = {}
        self._optional_after = tuple((n, self.stale_after.get(n, 0.02)) for n in self._optional_inputs)

    # ----- inputs -------------------------------------------------------
    def check_inputs(self, frame: SensorFrame) -> InputStatus:
        """Which inputs are stale or faulted this tick, with reasons.

        The common tick has every input fresh and healthy: that is checked first with
        the same comparisons :func:`_classify` makes, without building sets or reasons;
        anything else goes through the full classification (the same verdicts either way).
        """
        now = frame.t_s
        joints = frame.joints
        # the joint states apply() guards are the ones checked here: the controllers run in
        # between with the frame, and a plugin that popped or replaced an entry of its joints
        # dict (a dict, shared) must not take a joint out of the soft-limit guard
        self._checked_frame, self._checked_joints = frame, dict(joints)
        joints_after = self._joints_after
        ok = _OK
        isfinite = math.isfinite
        for joint in self.joint_names:
            state = joints.get(joint)
            if state is None:
                return self._classify_inputs(frame)
            meta = state.meta
            if (meta.health is not ok or now - meta.t_sample_s > joints_after
                    or not (isfinite(state.position_rad) and isfinite(state.velocity_rad_s))):
                return self._classify_inputs(frame)
        for name, after in self._optional_after:
            sample = frame.load_cell if name == "load_cell" else frame.insole if name == "insole" else frame.imu
            if sample is None:
                return self._classify_inputs(frame)
            meta = sample.meta
            if meta.health is not ok or now - meta.t_sample_s > after:
                return self._classify_inputs(frame)
        return InputStatus(_NO_INPUTS, _NO_INPUTS, {})

    def _classify_inputs(self, frame: SensorFrame) -> InputStatus:
        now = frame.t_s
        stale: set[str] = set()
        faulted: set[str] = set()
        reasons: dict[str, str] = {}
        joints_after = self.stale_after.get("joints", 0.02)
        for joint in self.joint_names:
            state = frame.joints.get(joint)
            verdict, why = _classify(state.meta if state else None, now, joints_after)
            if verdict == "ok" and state is not None and not (
                    math.isfinite(state.position_rad) and math.isfinite(state.velocity_rad_s)):
                verdict, why = "faulted", "non-finite position or velocity"
            if verdict != "ok":
                (stale if verdict == "stale" else faulted).add("joints")
                reasons["joints"] = f"{joint}: {why}"
        for name in self._optional_inputs:
            sample = frame.load_cell if name == "load_cell" else frame.insole if name == "insole" else frame.imu
            verdict, why = _classify(sample.meta if sample else None, now, self.stale_after.get(name, 0.02))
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
              inputs: InputStatus, extra_flags: SafetyFlag | int = 0) -> tuple[dict[str, float], bool, SafetyFlag]:
        """Return (torques to write, drives enabled, flags)."""
        # flags as a plain int until the return: every IntFlag operation builds an enum
        # member (about 1 us each, a dozen per tick)
        flags = int(extra_flags)
        if inputs.stale:
            flags |= _STALE_INPUT
        if inputs.faulted:
            flags |= _FAULTED_INPUT
        enabled = True
        out: dict[str, float] = {}
        drives_lost = "joints" in inputs.stale or "joints" in inputs.faulted
        last = self._last_int
        changed = (flags ^ last) & _FALLBACK
        recovered = last & _DRIVES_LOST and not drives_lost
        if changed or recovered:
            self.gentle_until_s = t + self.config.restart_ramp_s
        gentle = t < self.gentle_until_s
        estopped = self.estopped
        joints = self._checked_joints if frame is self._checked_frame else frame.joints
        previous = self.previous
        isfinite, copysign = math.isfinite, math.copysign
        # per joint: beyond the soft limit remove torque into the limit and add a restoring
        # spring, saturate, slew-limit (the constants looked up once at construction)
        for joint, limit, step_normal, step_gentle, q_min, q_max in self._joint_consts:
            tau = requested.get(joint, 0.0)
            state = joints.get(joint)
            if not isfinite(tau):
                flags |= _NON_FINITE
                tau = 0.0
            if estopped:
                flags |= _ESTOP
                damping = self._estop_damping and state is not None and not drives_lost
                tau = -self._damping_gain * state.velocity_rad_s if damping and state else 0.0
            elif state is not None:
                q = state.position_rad
                if q > q_max:
                    tau = min(tau, 0.0) - self._stiffness * (q - q_max)
                    flags |= _JOINT_LIMIT
                elif q < q_min:
                    tau = max(tau, 0.0) + self._stiffness * (q_min - q)
                    flags |= _JOINT_LIMIT
            # clamp on any excess (the same bits as always); flag only an excess beyond the
            # tolerance: a solver's last digits on a bound it planned to is not an action
            if abs(tau) > limit:
                if abs(tau) > limit + _TOL:
                    flags |= _TORQUE_SATURATED
                tau = copysign(limit, tau)
            step = step_gentle if gentle else step_normal
            before = previous[joint]
            if not estopped and abs(tau - before) > step:
                if abs(tau - before) > step + _TOL:
                    flags |= _RATE_LIMITED
                tau = before + copysign(step, tau - before)
            if drives_lost:
                tau = 0.0
            if not isfinite(tau):  # checked last: nothing above may pass a NaN to a drive
                flags |= _NON_FINITE
                tau = 0.0
            out[joint] = tau
            previous[joint] = tau
        if drives_lost:
            flags |= _DRIVES_LOST
            enabled = False
        result = _FLAGS.get(flags)
        if result is None:
            result = _FLAGS[flags] = SafetyFlag(flags)
        if flags != last:  # no edge, no event: the common tick skips the scan
            self._edge_events(t, result, inputs)
        return out, enabled, result

    def _edge_events(self, t: float, flags: SafetyFlag, inputs: InputStatus) -> None:
        rising = flags & ~self._last_flags
        for flag, kind in _EDGE_NAMES.items():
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
                self._pending.append(SafetyEvent(t, _EDGE_NAMES[flag] + "_cleared", "input recovered"))
        self._last_flags = flags
        self._last_int = int(flags)

    def drain_events(self) -> list[SafetyEvent]:
        if not self._pending:
            return []
        events, self._pending = self._pending, []
        return events
