"""`prosthesis run --record`, then SIGKILL of the whole process group, then the record read
back: the procedure shared by the crash-safety tests.

The kill moment is a tick count, not a delay: the run is killed as soon as ``kill_after_ticks``
ticks are on disk, so the test proves the same thing on an idle or a loaded machine (what the
recorder had flushed survives ``kill -9`` intact). How much wall time a crash can cost (the
flush horizon) is a speed figure: ``bench/trial_recorder.py`` measures it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from framework.trial.mcap_io import RecordData, read_record
from framework.trial.model import RECORD_FILE
from tests.trials.synthetic import REPO
from tests.trials.test_schemas import assert_ticks_equal
from tests.waiting import wait_until

PROSTHESIS = [sys.executable, "-m", "framework.cli"]


def wait_for_ticks_on_disk(trials: Path, n: int, timeout_s: float) -> RecordData:
    """Poll the (growing, unfinished) record under ``trials`` until it holds ``n`` ticks;
    returns what was on disk then. Reading it mid-write is reading a crash-cut file."""
    def enough() -> RecordData | None:
        records = list(trials.glob(f"*/{RECORD_FILE}"))
        if not records:
            return None
        data = read_record(records[0])
        return data if len(data.ticks) >= n else None
    return wait_until(enough, timeout_s, period_s=0.1, what=f"{n} ticks recorded under {trials}")


def kill9_recorded_run(config: Path, trials: Path, kill_after_ticks: int,
                       timeout_s: float = 120.0) -> tuple[RecordData, RecordData]:
    """Run ``config`` recorded under ``trials``, SIGKILL the group once ``kill_after_ticks``
    ticks are on disk; returns (the record read back after the kill, what was on disk just
    before it)."""
    proc = subprocess.Popen([*PROSTHESIS, "run", str(config), "--duration", "600", "--record", str(trials)],
                            stdout=subprocess.PIPE, text=True, cwd=REPO, process_group=0)
    try:
        before = wait_for_ticks_on_disk(trials, kill_after_ticks, timeout_s)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    (trial_dir,) = [p for p in trials.iterdir() if p.is_dir()]  # beside it: clinic.sqlite
    return read_record(trial_dir / RECORD_FILE), before


def assert_survives_kill(data: RecordData, before: RecordData) -> None:
    """A killed record: no footer, no duplicates, ticks 0..n-1 without a gap, and every
    tick that was on disk before the kill still there, unchanged."""
    assert not data.complete and data.duplicates == {}
    assert data.ticks["seq"].tolist() == list(range(len(data.ticks)))
    assert len(data.ticks) >= len(before.ticks) > 0
    assert_ticks_equal(data.ticks[:len(before.ticks)], before.ticks)
