"""The controllers plan within the safety layer's limits (framework/limits.py,
docs/decisions/walking.md "Consistent limits: one set of limits").

In a simulated walk the knee's written torque is the knee controller's own torque on every
tick, bit for bit: the safety layer never had to change it. With planning switched off the
same walk has ticks where the safety layer slew-limits the knee."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from framework.config.loader import load_config
from framework.config.models import SafetyConfig
from framework.limits import joint_limits
from framework.safety import SafetyFlag
from framework.signals import JOINT_NAMES
from framework.trial.executors import simulate

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
KNEE = JOINT_NAMES.index("knee")


def _walk(plan: bool, name: str) -> np.ndarray:
    config = load_config(CONFIGS / "sim_rubber_floor.yaml", [
        "duration_s=8", "scheduler.realtime=false", "dashboard.enabled=false", "recording.enabled=false",
        f"telemetry.name=test_plan_{name}", "telemetry.capacity=2048", "controllers.knee.params.epsilon=0.025",
        f"controllers.knee.params.plan_within_limits={str(plan).lower()}"])
    ticks, events, _ = simulate(config)
    assert not [e for e in events if e["kind"] == "fall"]
    return ticks


@pytest.mark.slow
def test_the_knee_command_passes_the_safety_layer_unchanged() -> None:
    planned, unplanned = _walk(True, "on"), _walk(False, "off")
    ctrl, cmd = planned["torque_ctrl_nm"][:, KNEE], planned["torque_cmd_nm"][:, KNEE]
    assert len(ctrl) > 1000
    np.testing.assert_array_equal(ctrl, cmd)
    step = joint_limits(SafetyConfig(), load_config(CONFIGS / "sim_rubber_floor.yaml").device,
                        ("knee",), 166.0)["knee"].step_nm
    # the slew binds in this walk: the knee moves by a full step on some ticks
    assert np.sum(np.abs(np.diff(cmd)) >= step * (1 - 1e-9)) > 20
    assert np.max(np.abs(np.diff(cmd))) <= step * (1 + 1e-12)
    # without planning the safety layer changes the knee's command and flags it
    changed = unplanned["torque_ctrl_nm"][:, KNEE] != unplanned["torque_cmd_nm"][:, KNEE]
    rate_flagged = (unplanned["safety_flags"] & int(SafetyFlag.RATE_LIMITED)) != 0
    assert changed.sum() > 20 and rate_flagged.sum() > 20
