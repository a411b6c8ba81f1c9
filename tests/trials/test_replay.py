"""Replay of recorded trials through the same and another controller."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from framework.trial import replay_main
from framework.trial.mcap_io import read_record
from framework.trial.replay import ReplayError
from tests.trials.conftest import record_trial


@pytest.fixture(scope="module")
def bench_trial(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2 s bench-stand trial recorded by the real loop and recorder."""
    return record_trial(tmp_path_factory.mktemp("bench"), "rp", "duration_s: 2.0\n", 60)


@pytest.mark.slow
def test_same_controller_reproduces_the_recorded_torques(bench_trial: Path) -> None:
    result = replay_main(bench_trial, "joint_pd", [])
    assert result["ticks"] == 1000 and result["gaps"] == 0
    assert result["max_abs_diff_nm"]["knee"] <= 1e-9
    assert result["max_abs_diff_nm"]["ankle"] <= 1e-9
    assert result["recorded_rms_nm"]["knee"] > 1.0  # the PD really worked on the stand
    saved = np.load(result["torques_file"])
    recorded = read_record(bench_trial / "record.mcap").ticks["torque_ctrl_nm"]
    np.testing.assert_array_equal(saved["recorded_nm"], recorded)


@pytest.mark.slow
def test_another_controller_runs_and_differs(bench_trial: Path) -> None:
    result = replay_main(bench_trial, "zero_torque", [])
    assert result["controller"] == "zero_torque" and result["recorded_controller"] == "joint_pd"
    assert result["replayed_rms_nm"]["knee"] == 0.0
    assert result["rms_diff_nm"]["knee"] == pytest.approx(result["recorded_rms_nm"]["knee"])


@pytest.mark.slow
def test_gain_override_changes_the_replayed_torque(bench_trial: Path) -> None:
    base = replay_main(bench_trial, "joint_pd", [])
    doubled = replay_main(bench_trial, "joint_pd", ["controllers.slots.knee.params.kp_nm_rad=80.0"])
    assert doubled["max_abs_diff_nm"]["knee"] > 1.0
    assert base["max_abs_diff_nm"]["knee"] <= 1e-9


def test_unknown_controller_is_a_clear_error(bench_trial: Path) -> None:
    with pytest.raises(ReplayError, match="no_such_controller"):
        replay_main(bench_trial, "no_such_controller", [])
