"""Step-cycle cutting and RMSE scoring on hand-made domain sequences."""

from __future__ import annotations

import numpy as np
import pytest

from framework.trial.scoring import ScoringError, StepCycle, score_arrays, step_cycles


def test_cycles_run_from_strike_to_strike() -> None:
    domain = np.array([1, 1, 0, 0, 0, 1, 1, 0, 0, 1, 0, 1])
    assert step_cycles(domain) == [StepCycle(2, 5, 7), StepCycle(7, 9, 10)]


def test_rmse_pools_domains_over_scored_cycles_after_warmup() -> None:
    # 6 cycles of 10 ticks (6 stance, 4 swing); cycle k has stance error k and swing error 10 k
    domain = np.tile([0] * 6 + [1] * 4, 6)
    domain = np.concatenate([[1], domain, [0]])
    cycle = np.concatenate([[0], np.repeat(np.arange(6), 10), [0]])
    stance = domain == 0
    error = np.where(stance, cycle * 1.0, cycle * 10.0)
    t = np.arange(domain.size) * 0.01
    score = score_arrays(t, domain, error, np.zeros_like(error), warmup_cycles=2, n_cycles=3,
                         min_domain_s=0.0)
    assert score.cycles_total == 6 and score.cycles_scored == 3 and score.steps == 7
    assert score.stance_rmse_rad == pytest.approx(np.sqrt((4 + 9 + 16) / 3))
    assert score.swing_rmse_rad == pytest.approx(10 * np.sqrt((4 + 9 + 16) / 3))
    assert score.t_start_s == pytest.approx(t[21])


def test_nan_desired_is_left_out_and_too_few_cycles_give_nan() -> None:
    domain = np.array([1, 0, 0, 1, 0, 0, 1, 0])
    knee = np.array([0.0, 1.0, np.nan, 2.0, 3.0, 3.0, 2.0, 0.0])
    score = score_arrays(np.arange(8.0), domain, knee, np.zeros(8), warmup_cycles=0, min_domain_s=0)
    assert score.stance_rmse_rad == pytest.approx(np.sqrt((1 + 9 + 9) / 3))
    empty = score_arrays(np.arange(8.0), domain, knee, np.zeros(8), warmup_cycles=5)
    assert empty.cycles_scored == 0 and np.isnan(empty.stance_rmse_rad)


def test_mismatched_arrays_are_rejected() -> None:
    with pytest.raises(ScoringError, match="one length"):
        score_arrays(np.zeros(3), np.zeros(4), np.zeros(3), np.zeros(3))


def test_short_contact_blips_in_swing_are_not_steps() -> None:
    # per cycle: 20 stance, 6 swing, a 2-tick toe scuff read as stance, 12 swing
    one = [0] * 20 + [1] * 6 + [0] * 2 + [1] * 12
    domain = np.array([1] * 5 + one * 5 + [0])
    t = np.arange(domain.size) * 0.01
    knee = np.zeros(domain.size)
    raw = score_arrays(t, domain, knee, knee, warmup_cycles=0, min_domain_s=0.0)
    merged = score_arrays(t, domain, knee, knee, warmup_cycles=0, min_domain_s=0.05)
    assert raw.steps == 11 and merged.steps == 5  # raw: two per cycle plus the final strike
    assert merged.cycles_total == 4
    assert step_cycles(domain, min_run=5)[0] == StepCycle(5, 25, 45)


def test_cells_average_complete_trials_only_and_count_the_rest() -> None:
    from framework.trial.scoring import TrialResult, aggregate_cell, trial_complete

    walked = [TrialResult(0.05, 0.08, 11, 0, 30, 0), TrialResult(0.07, 0.10, 11, 0, 31, 1)]
    fell = TrialResult(0.30, 0.40, 3, 1, 5, 2)              # fell after 3 scored cycles
    short = TrialResult(0.04, 0.05, 9, 0, 20, 3)            # ended before its 11 cycles
    broken = TrialResult(float("nan"), float("nan"), 0, 0, 0, 4, error="RuntimeError: x")
    assert [trial_complete(r, 11) for r in (*walked, fell, short, broken)] == [True, True, False, False, False]
    cell = aggregate_cell([*walked, fell, short, broken], scored_cycles=11)
    assert cell["trials"] == 5 and cell["n_complete"] == 2 and cell["complete_seeds"] == [0, 1]
    assert cell["falls"] == 1 and cell["cycles_scored"] == 22 and cell["steps"] == 0
    assert cell["seeds"] == [0, 1, 2, 3, 4]
    assert cell["stance_rmse_rad"]["mean"] == pytest.approx(0.06)       # the fall's 0.30 is not in it
    assert cell["stance_rmse_rad"]["std"] == pytest.approx(np.std([0.05, 0.07], ddof=1))
    none = aggregate_cell([fell], scored_cycles=11)
    assert none["n_complete"] == 0 and none["stance_rmse_rad"] == {"mean": None, "std": None}
