"""`prosthesis run --record` with the real control loop (bench-stand HAL)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from framework.trial.mcap_io import read_record
from framework.trial.model import RECORD_FILE, load_trial_info
from tests.trials.kill9 import PROSTHESIS, assert_survives_kill, kill9_recorded_run
from tests.trials.synthetic import REPO


@pytest.mark.slow
def test_normal_stop_holds_every_tick(config_file: Path, tmp_path: Path) -> None:
    result = subprocess.run([*PROSTHESIS, "run", str(config_file), "--duration", "2", "--record",
                             str(tmp_path / "trials"), "--json"], capture_output=True, text=True,
                            cwd=REPO, timeout=120, check=True)
    lines = result.stdout.strip().splitlines()
    trial_dir = Path(lines[0].split("=", 1)[1])
    summary = json.loads(lines[-1])
    data = read_record(trial_dir / RECORD_FILE)
    assert data.complete
    assert len(data.ticks) == summary["ticks"] == 1000
    assert data.ticks["seq"].tolist() == list(range(1000))
    info = load_trial_info(trial_dir)
    assert info.stop_reason == "producer closed" and info.loss.ticks_lost == 0
    assert info.ring["rate_hz"] == 500.0


@pytest.mark.slow
def test_kill9_of_a_running_loop_and_recorder(config_file: Path, tmp_path: Path) -> None:
    # killed 2.7 s of loop time (500 Hz) into the recorded trial
    data, before = kill9_recorded_run(config_file, tmp_path / "trials", kill_after_ticks=1350)
    assert_survives_kill(data, before)
