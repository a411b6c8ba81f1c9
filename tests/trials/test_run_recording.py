"""`prosthesis run --record` with the real control loop (bench-stand HAL)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from framework.trial.mcap_io import read_record
from framework.trial.model import RECORD_FILE, load_trial_info
from tests.trials.synthetic import REPO

PROSTHESIS = [sys.executable, "-m", "framework.cli"]


@pytest.mark.slow
def test_normal_stop_holds_every_tick(config_file: Path, tmp_path: Path) -> None:
    result = subprocess.run([*PROSTHESIS, "run", str(config_file), "--duration", "2", "--record",
                             str(tmp_path / "trials"), "--json"], capture_output=True, text=True,
                            cwd=REPO, timeout=60, check=True)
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
    proc = subprocess.Popen([*PROSTHESIS, "run", str(config_file), "--duration", "60", "--record",
                             str(tmp_path / "trials")], stdout=subprocess.PIPE, text=True, cwd=REPO,
                            process_group=0)
    try:
        deadline = time.monotonic() + 30
        while not list((tmp_path / "trials").glob("*/record.mcap")):
            assert time.monotonic() < deadline, "recorder never opened its record"
            time.sleep(0.05)
        time.sleep(2.7)
        kill_ns = time.time_ns()
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    (trial_dir,) = list((tmp_path / "trials").iterdir())
    data = read_record(trial_dir / RECORD_FILE)
    assert not data.complete and data.duplicates == {}
    assert data.ticks["seq"].tolist() == list(range(len(data.ticks)))
    assert int(data.ticks["wall_ns"][-1]) >= kill_ns - 1_000_000_000
