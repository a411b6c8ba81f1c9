"""framework.gaitopt.diagnose: the phase coordinate is the model's, and the per-stride reading of
a real closed-loop record agrees with the estimator's own rules."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from framework.config.device import DeviceSpec
from framework.config.loader import load_config
from framework.gait import StancePhase, load_gait
from framework.gaitopt.diagnose import phase_coordinate, strides, summary
from framework.model import DeviceModel
from framework.trial.executors import simulate
from tests.gaitopt.conftest import CONFIGS


def test_phase_coordinate_is_the_hip_over_the_models_sole(ampro3: DeviceSpec) -> None:
    gait = load_gait(CONFIGS / "gaits" / "optimized_subject1.yaml")
    phase = StancePhase(gait.phase)
    model = DeviceModel(ampro3)
    rng = np.random.default_rng(4)
    q = np.zeros((20, 5))
    q[:, 2:] = rng.uniform(-0.6, 0.6, (20, 3))
    got = phase_coordinate(q, ampro3, phase)
    for i in range(20):
        model.forward_kinematics(q[i])
        want = phase.coordinate(model.pose("socket")[0] - model.pose("sole")[0], float(q[i, 2]))
        assert abs(got[i] - want) < 1e-12


@pytest.mark.slow
def test_strides_of_a_closed_loop_walk_follow_the_estimators_rules() -> None:
    config = load_config(CONFIGS / "sim_rubber_floor.yaml", [
        "gait=optimized_subject1", "duration_s=10", "scheduler.realtime=false", "dashboard.enabled=false",
        "recording.enabled=false", f"telemetry.name=test_diag{os.getpid()}", "telemetry.capacity=4096",
        # the flat-foot gait has no loading response: the previous ankle law (future_work.yaml)
        "controllers.ankle.params.stance_law=bandwidth", "controllers.ankle.params.swing_setpoint=gait",
        "controllers.ankle.params.ground_bound=false", "controllers.ankle.fallback.params.stance_law=bandwidth"])
    ticks, events, _ = simulate(config)
    assert not [e for e in events if e["kind"] == "fall"]
    gait = load_gait(CONFIGS / "gaits" / "optimized_subject1.yaml")
    rows = strides(ticks, gait, config.device)
    assert len(rows) >= 3
    ph = gait.phase
    for r in rows:
        # adapt_swing_duration: the swing's time phase runs over the file's non-stance duration
        # scaled by the stance just measured (one tick of rounding in the slope's fit)
        rule = ph.non_stance_duration_s * r.stance_s / ph.stance_duration_s
        assert abs(r.swing_expected_s - rule) < 1e-6, (r.swing_expected_s, rule)
        assert 0.0 <= r.tau_at_strike <= 1.0 and 0.0 <= r.swing_tau_at_strike <= 1.0
        assert r.swing_knee_peak_desired_rad > r.swing_knee_peak_rad - 0.5
        assert math.isfinite(r.x_at_strike_m) and r.x_at_lift_off_m > r.x_at_strike_m
    s = summary(rows, gait)
    assert s["strides"] == len(rows)
    assert s["gait"]["stance_fraction"] == pytest.approx(0.5)
    assert 0.4 < s["stance_fraction_walked"] < 0.7
