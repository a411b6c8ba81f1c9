"""`prosthesis run --record`, then SIGKILL of the whole process group, then the record read
back: the procedure shared by the crash-safety tests."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from framework.trial.mcap_io import RecordData, read_record
from framework.trial.model import RECORD_FILE
from tests.trials.synthetic import REPO

PROSTHESIS = [sys.executable, "-m", "framework.cli"]


def kill9_recorded_run(config: Path, trials: Path, delay_s: float, open_timeout_s: float) -> tuple[RecordData, int]:
    """Run ``config`` recorded under ``trials``, SIGKILL the group ``delay_s`` after the record
    file exists, and return the record and the kill time (``time.time_ns()``)."""
    proc = subprocess.Popen([*PROSTHESIS, "run", str(config), "--duration", "60", "--record", str(trials)],
                            stdout=subprocess.PIPE, text=True, cwd=REPO, process_group=0)
    try:
        deadline = time.monotonic() + open_timeout_s
        while not list(trials.glob("*/record.mcap")):
            assert time.monotonic() < deadline, "recorder never opened its record"
            time.sleep(0.05)
        time.sleep(delay_s)
        kill_ns = time.time_ns()
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    (trial_dir,) = [p for p in trials.iterdir() if p.is_dir()]  # beside it: clinic.sqlite
    return read_record(trial_dir / RECORD_FILE), kill_ns


def assert_all_ticks_up_to_one_second_before(data: RecordData, kill_ns: int) -> None:
    assert not data.complete and data.duplicates == {}
    assert data.ticks["seq"].tolist() == list(range(len(data.ticks)))
    assert int(data.ticks["wall_ns"][-1]) >= kill_ns - 1_000_000_000
