"""One set of limits (framework/limits.py): the safety layer enforces exactly the numbers the
controllers plan with, so a torque inside this tick's window passes the safety layer
unchanged and unflagged, and one outside it is clamped and flagged."""

from __future__ import annotations

import math
import random

import pytest

from framework.config import load_config
from framework.config.models import HalConfig, SafetyConfig
from framework.limits import ACTION_TOLERANCE_NM, JointLimits, joint_limits
from framework.safety import InputStatus, SafetyFlag, SafetyLayer
from framework.signals import JointState, SampleMeta, SensorFrame
from tests.conftest import CONFIGS

DEVICE = load_config(CONFIGS / "bench_stand.yaml").device
JOINTS = ("knee", "ankle")
OK = InputStatus(frozenset(), frozenset(), {})


def test_limits_are_the_safety_layers_own() -> None:
    config = SafetyConfig(torque_limit_scale=0.8, joint_limit_margin_rad=0.05)
    safety = SafetyLayer(config, HalConfig(), DEVICE, JOINTS, 166.0, frozenset({"joints"}))
    limits = joint_limits(config, DEVICE, JOINTS, 166.0)
    for joint in JOINTS:
        lim = limits[joint]
        spec = getattr(DEVICE.joints, joint)
        assert lim.torque_nm == safety.torque_limit[joint] == spec.torque_limit_nm * 0.8
        assert lim.rate_nm_s == safety.rate_limit[joint] == pytest.approx(lim.torque_nm / 0.05)
        assert lim.step_nm == lim.rate_nm_s * (1.0 / 166.0)
        assert lim.position_max_rad == safety.position_max[joint] == spec.position_max_rad - 0.05
        assert lim.position_min_rad == safety.position_min[joint] == spec.position_min_rad + 0.05
    fixed = joint_limits(SafetyConfig(torque_rate_limit_nm_s=500.0), DEVICE, ("knee",), 1000.0)["knee"]
    assert fixed.rate_nm_s == 500.0 and fixed.step_nm == pytest.approx(0.5)


def test_torque_window() -> None:
    lim = JointLimits(torque_nm=96.0, rate_nm_s=1920.0, step_nm=11.6, position_min_rad=0.0, position_max_rad=1.0)
    assert lim.torque_window(None) == (-96.0, 96.0)  # nothing written yet: the full box
    assert lim.torque_window(math.nan) == (-96.0, 96.0)
    assert lim.torque_window(10.0) == (pytest.approx(-1.6), pytest.approx(21.6))
    assert lim.torque_window(90.0) == (pytest.approx(78.4), 96.0)  # the peak caps the slew
    assert lim.torque_window(90.0, peak_nm=50.0) == (pytest.approx(78.4),) * 2  # beyond its own peak: one step down
    assert lim.torque_window(-90.0, peak_nm=50.0) == (pytest.approx(-78.4),) * 2
    assert lim.torque_window(0.0, peak_nm=200.0) == (pytest.approx(-11.6), pytest.approx(11.6))  # never above the peak
    assert lim.shape(50.0, 10.0) == pytest.approx(21.6)
    assert lim.shape(-50.0, 10.0) == pytest.approx(-1.6)
    assert lim.shape(5.0, 10.0) == 5.0
    assert math.isnan(lim.shape(math.nan, 10.0))  # the manager's fallback handles it


@pytest.mark.parametrize("rate_hz", [166.0, 1000.0])
def test_a_shaped_torque_passes_the_safety_layer_unchanged(rate_hz: float) -> None:
    """A random stream of requests, each shaped into the window of the torque written last tick:
    the safety layer writes every one bit for bit and never flags saturation or slew; the same
    stream unshaped is clamped and flagged."""
    config = SafetyConfig()
    limits = joint_limits(config, DEVICE, JOINTS, rate_hz)
    shaped_layer = SafetyLayer(config, HalConfig(), DEVICE, JOINTS, rate_hz, frozenset({"joints"}))
    raw_layer = SafetyLayer(config, HalConfig(), DEVICE, JOINTS, rate_hz, frozenset({"joints"}))
    rng = random.Random(7)
    raw_flags = 0
    for i in range(3000):
        t = i / rate_hz
        # positions inside the soft limits: the joint-limit guard is not what this tests
        states = {j: JointState(j, 0.5 * (limits[j].position_min_rad + limits[j].position_max_rad), 0.0, 0.0,
                                SampleMeta(t, t, i)) for j in JOINTS}
        frame = SensorFrame(t, states, None, None, None)
        wanted = {j: rng.choice((rng.gauss(0.0, 80.0), 1e3, -1e3)) for j in JOINTS}
        shaped = {j: limits[j].shape(wanted[j], shaped_layer.previous[j]) for j in JOINTS}
        out, _, flags = shaped_layer.apply(t, shaped, frame, OK)
        assert out == shaped, i
        assert not flags & (SafetyFlag.RATE_LIMITED | SafetyFlag.TORQUE_SATURATED), i
        _, _, raw = raw_layer.apply(t, wanted, frame, OK)
        raw_flags += bool(raw & SafetyFlag.RATE_LIMITED)
    assert raw_flags > 1000


def test_flags_fire_beyond_the_tolerance_only() -> None:
    """The clamp acts on any excess (same bits as before); the flag only beyond 1e-9 N m."""
    config = SafetyConfig()
    layer = SafetyLayer(config, HalConfig(), DEVICE, ("knee",), 166.0, frozenset({"joints"}))
    lim = layer.limits["knee"]
    state = {"knee": JointState("knee", 0.5, 0.0, 0.0, SampleMeta(0.0, 0.0, 0))}
    frame = SensorFrame(0.0, state, None, None, None)
    out, _, flags = layer.apply(0.0, {"knee": lim.step_nm + 0.5 * ACTION_TOLERANCE_NM}, frame, OK)
    assert out["knee"] == lim.step_nm and not flags & SafetyFlag.RATE_LIMITED
    out, _, flags = layer.apply(0.006, {"knee": out["knee"] + lim.step_nm + 1e-6}, frame, OK)
    assert out["knee"] == pytest.approx(2 * lim.step_nm) and flags & SafetyFlag.RATE_LIMITED
