"""``SafetyLayer.apply`` (constants per joint looked up once, flags by value from a cache)
gives the same torques, drive enable, flags and events as the per-tick-lookup version it
replaced (kept here verbatim as the reference), on a seeded random stream of ticks: torques
with NaN / inf / huge values, positions around and beyond the soft limits, e-stops and
resets in both e-stop modes, stale / faulted joints and other inputs, fallback edges with
the restart ramp, and drives lost and back."""

from __future__ import annotations

import math
import random
import struct

import pytest

from framework.config import load_config
from framework.config.models import HalConfig, SafetyConfig
from framework.limits import ACTION_TOLERANCE_NM
from framework.safety import (
    _DRIVES_LOST,
    _ESTOP,
    _FALLBACK,
    _FAULTED_INPUT,
    _JOINT_LIMIT,
    _NON_FINITE,
    _RATE_LIMITED,
    _STALE_INPUT,
    _TORQUE_SATURATED,
    InputStatus,
    SafetyFlag,
    SafetyLayer,
)
from framework.signals import JointState, SampleMeta, SensorFrame
from tests.conftest import CONFIGS

DEVICE = load_config(CONFIGS / "bench_stand.yaml").device


class ReferenceSafety(SafetyLayer):
    """The apply of main before the fast version, verbatim but for one later, deliberate change:
    the saturation and slew flags fire only on an excess beyond ``ACTION_TOLERANCE_NM`` (the
    clamp itself is unchanged; framework/limits.py)."""

    def apply(self, t: float, requested: dict[str, float], frame: SensorFrame,  # type: ignore[override]
              inputs: InputStatus, extra_flags: SafetyFlag | int = 0) -> tuple[dict[str, float], bool, SafetyFlag]:
        flags = int(extra_flags)
        if inputs.stale:
            flags |= _STALE_INPUT
        if inputs.faulted:
            flags |= _FAULTED_INPUT
        enabled = True
        out: dict[str, float] = {}
        drives_lost = "joints" in inputs.stale or "joints" in inputs.faulted
        last = int(self._last_flags)
        changed = (flags ^ last) & _FALLBACK
        recovered = last & _DRIVES_LOST and not drives_lost
        if changed or recovered:
            self.gentle_until_s = t + self.config.restart_ramp_s
        gentle = t < self.gentle_until_s
        estopped = self.estopped
        joints = frame.joints
        for joint in self.joint_names:
            tau = requested.get(joint, 0.0)
            state = joints.get(joint)
            if not math.isfinite(tau):
                flags |= _NON_FINITE
                tau = 0.0
            if estopped:
                flags |= _ESTOP
                damping = self.config.estop_mode == "damping" and state is not None and not drives_lost
                tau = -self.config.estop_damping_nm_s_rad * state.velocity_rad_s if damping and state else 0.0
            elif state is not None:
                tau, hit = self._joint_limit_guard(joint, tau, state.position_rad)
                if hit:
                    flags |= _JOINT_LIMIT
            limit = self.torque_limit[joint]
            if abs(tau) > limit:
                if abs(tau) > limit + ACTION_TOLERANCE_NM:
                    flags |= _TORQUE_SATURATED
                tau = math.copysign(limit, tau)
            rate = min(self.rate_limit[joint], self.gentle_rate[joint]) if gentle else self.rate_limit[joint]
            step = rate * self.dt
            previous = self.previous[joint]
            if not estopped and abs(tau - previous) > step:
                if abs(tau - previous) > step + ACTION_TOLERANCE_NM:
                    flags |= _RATE_LIMITED
                tau = previous + math.copysign(step, tau - previous)
            if drives_lost:
                tau = 0.0
            if not math.isfinite(tau):
                flags |= _NON_FINITE
                tau = 0.0
            out[joint] = tau
            self.previous[joint] = tau
        if drives_lost:
            flags |= _DRIVES_LOST
            enabled = False
        result = SafetyFlag(flags)
        if flags != last:
            self._edge_events(t, result, inputs)
        return out, enabled, result

    def _joint_limit_guard(self, joint: str, tau: float, q: float) -> tuple[float, bool]:
        k = self.config.joint_limit_stiffness_nm_rad
        if q > self.position_max[joint]:
            return min(tau, 0.0) - k * (q - self.position_max[joint]), True
        if q < self.position_min[joint]:
            return max(tau, 0.0) + k * (self.position_min[joint] - q), True
        return tau, False


def bits(values: dict[str, float]) -> dict[str, bytes]:
    return {k: struct.pack("<d", v) for k, v in values.items()}


@pytest.mark.parametrize("settings", [
    {}, {"estop_mode": "damping", "estop_damping_nm_s_rad": 3.0},
    {"torque_rate_limit_nm_s": 5e4, "restart_ramp_s": 0.0, "torque_limit_scale": 0.5},
    {"restart_ramp_s": 0.3, "joint_limit_margin_rad": 0.1, "joint_limit_stiffness_nm_rad": 500.0},
])
def test_apply_equals_the_reference(settings: dict[str, float | str]) -> None:
    config = SafetyConfig(**settings)  # type: ignore[arg-type]
    joints = ("knee", "ankle")
    fast = SafetyLayer(config, HalConfig(), DEVICE, joints, 1000.0, frozenset({"joints", "imu"}))
    ref = ReferenceSafety(config, HalConfig(), DEVICE, joints, 1000.0, frozenset({"joints", "imu"}))
    rng = random.Random(20261217)
    specs = {"knee": DEVICE.joints.knee, "ankle": DEVICE.joints.ankle}
    torques = (math.nan, math.inf, -math.inf, 1e300, -0.0, 0.0)
    seen = 0
    for i in range(6000):
        t = 1.0 + i * 0.001
        requested = {}
        for j in joints:
            if rng.random() < 0.9:
                requested[j] = rng.choice(torques) if rng.random() < 0.1 else rng.gauss(0.0, 60.0)
        states = {}
        for j in joints:
            if rng.random() < 0.95:
                lo, hi = specs[j].position_min_rad, specs[j].position_max_rad
                q = rng.choice((lo - 0.02, lo + 0.01, hi - 0.01, hi + 0.05, math.nan)) if rng.random() < 0.3 \
                    else rng.uniform(lo, hi)
                states[j] = JointState(j, q, rng.gauss(0.0, 2.0), 0.0, SampleMeta(t, t, i))
        frame = SensorFrame(t, states, None, None, None)
        r = rng.random()
        stale = frozenset({"joints"}) if r < 0.03 else frozenset({"imu"}) if r < 0.08 else frozenset()
        faulted = frozenset({"joints"}) if 0.08 <= r < 0.1 else frozenset({"imu"}) if 0.1 <= r < 0.13 else frozenset()
        status = InputStatus(stale, faulted, {name: "why" for name in stale | faulted})
        extra = rng.choice((0, 0, 0, 0, _FALLBACK, SafetyFlag.CONTROLLER_FAILED))
        if rng.random() < 0.005:
            fast.estop(t, "button", "test")
            ref.estop(t, "button", "test")
        if rng.random() < 0.004:
            assert fast.reset(t, "test") == ref.reset(t, "test")
        got, want = fast.apply(t, requested, frame, status, extra), ref.apply(t, requested, frame, status, extra)
        assert bits(got[0]) == bits(want[0]), i
        assert got[1] == want[1] and got[2] is want[2], i
        assert type(got[2]) is SafetyFlag
        assert fast.drain_events() == ref.drain_events(), i
        assert fast.gentle_until_s == ref.gentle_until_s or (math.isinf(fast.gentle_until_s)
                                                              and fast.gentle_until_s == ref.gentle_until_s)
        seen |= int(want[2])
    # the stream reached every flag apply sets
    for flag in (_TORQUE_SATURATED, _RATE_LIMITED, _JOINT_LIMIT, _STALE_INPUT, _ESTOP, _DRIVES_LOST, _NON_FINITE,
                 _FAULTED_INPUT, _FALLBACK):
        assert seen & flag, flag
