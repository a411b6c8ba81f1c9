"""Per-step metrics online, against the offline scoring of the same ticks."""

from __future__ import annotations

import numpy as np
import pytest

from framework.clinic.steps import StepTracker
from framework.trial.scoring import min_run_ticks, step_cycles
from tests.trials.synthetic import synthetic_ticks


@pytest.mark.parametrize("block", [1, 37, 5000])
def test_steps_match_the_offline_cycles(block: int) -> None:
    ticks = synthetic_ticks(4000, rate_hz=200.0, seed=4)
    tracker = StepTracker()
    for start in range(0, len(ticks), block):
        tracker.add(ticks[start:start + block])
    cycles = step_cycles(ticks["domain"], min_run_ticks(ticks["t_s"]))
    assert len(tracker.steps) == len(cycles) >= 10
    t = ticks["t_s"]
    err = ticks["joint_pos_rad"][:, 0] - ticks["desired_rad"][:, 0]
    for got, c in zip(tracker.steps, cycles, strict=True):
        assert got.t_start_s == t[c.start]
        assert got.stance_s == pytest.approx(t[c.swing_start] - t[c.start], abs=1e-12)
        assert got.swing_s == pytest.approx(t[c.end] - t[c.swing_start], abs=1e-12)
        assert got.cadence_steps_min == pytest.approx(120.0 / (t[c.end] - t[c.start]))
        stance = err[c.start:c.swing_start]
        swing = err[c.swing_start:c.end]
        assert got.knee_rmse_stance_rad == pytest.approx(np.sqrt(np.mean(stance**2)), rel=1e-12)
        assert got.knee_rmse_swing_rad == pytest.approx(np.sqrt(np.mean(swing**2)), rel=1e-12)
        knee = ticks["joint_pos_rad"][:, 0]
        assert got.peak_knee_swing_rad == pytest.approx(knee[c.swing_start:c.end].max())
        assert got.peak_knee_stance_rad == pytest.approx(knee[c.start:c.swing_start].max())
    # a 1.43 s stride at 60 % stance: the numbers a clinician reads
    assert np.mean([s.cadence_steps_min for s in tracker.steps]) == pytest.approx(120 / 1.43, rel=0.03)
    assert np.mean([s.stance_s for s in tracker.steps]) == pytest.approx(0.6 * 1.43, rel=0.03)


def test_blips_do_not_split_steps() -> None:
    ticks = synthetic_ticks(3000, rate_hz=200.0, seed=5)
    clean = StepTracker()
    clean.add(ticks)
    noisy = ticks.copy()
    swing = np.flatnonzero(noisy["domain"] == 1)
    noisy["domain"][swing[100:104]] = 0  # a 20 ms toe scuff in swing
    blipped = StepTracker()
    blipped.add(noisy)
    assert len(blipped.steps) == len(clean.steps)
