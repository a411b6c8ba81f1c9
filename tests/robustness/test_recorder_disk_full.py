"""A recorder whose disk fills (red team, session 22).

The disk is a file size limit (RLIMIT_FSIZE in the recorder child: a write past it fails with
EFBIG exactly as a full disk fails with ENOSPC), so no root and no real full disk is needed.
Before: the recorder died with a traceback (exit 1), trial.json kept no stop reason and the
wrong tick count. Now: exit 2 with one message naming the file, the cause, the ticks on disk
and the repair command; trial.json says the same; every tick flushed before the failure is
in the record, exactly, and the repair makes it whole.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
from pathlib import Path

from framework.telemetry import TelemetryWriter
from framework.trial.mcap_io import read_record
from framework.trial.model import RECORD_FILE, load_trial_info
from framework.trial.repair import repair_trial
from tests.trials.conftest import write_config
from tests.trials.synthetic import REPO, RING_METADATA, synthetic_ticks
from tests.trials.test_schemas import assert_ticks_equal
from tests.waiting import wait_until

LIMIT_BYTES = 250_000
BLOCK = 100


def ticks_on_disk(trial_dir: Path) -> int:
    """Ticks in the (growing) record; the recorder opens it just after it attached."""
    path = trial_dir / RECORD_FILE
    return len(read_record(path).ticks) if path.is_file() else 0


def _limit_file_size() -> None:
    resource.setrlimit(resource.RLIMIT_FSIZE, (LIMIT_BYTES, LIMIT_BYTES))


def test_a_full_disk_is_one_clear_error_and_keeps_every_flushed_tick(tmp_path: Path, telemetry_name: str) -> None:
    config = write_config(tmp_path / "run.yaml", telemetry_name, "recording: {flush_interval_s: 0.05}\n")
    trials = tmp_path / "trials"
    ticks = synthetic_ticks(BLOCK * 60)
    writer = TelemetryWriter(telemetry_name, 8192, RING_METADATA)
    proc = subprocess.Popen(
        [sys.executable, "-m", "framework.trial.recorder", str(config), "--dir", str(trials), "--attach-timeout", "60"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, preexec_fn=_limit_file_size)
    try:
        assert proc.stdout is not None
        trial_dir = Path(proc.stdout.readline().strip().split("=", 1)[1])
        assert proc.stdout.readline().startswith("attached=")
        confirmed = 0  # ticks known to be on disk (read back from the growing record)
        for start in range(0, len(ticks), BLOCK):
            for i in range(start, start + BLOCK):
                writer.ticks.publish(ticks[i])

            def flushed_or_failed(end: int = start + BLOCK) -> bool:
                return proc.poll() is not None or ticks_on_disk(trial_dir) >= end

            wait_until(flushed_or_failed, what="the block on disk or the recorder gone")
            if proc.poll() is not None:
                break
            confirmed = start + BLOCK
        else:
            raise AssertionError(f"{len(ticks)} ticks fit in {LIMIT_BYTES} bytes: raise the tick count")
    finally:
        writer.close()
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err  # before: 1, a traceback
    # a flush may have fallen inside a block: what is on disk is at least every confirmed block
    on_disk = len(read_record(trial_dir / RECORD_FILE).ticks)
    assert on_disk >= confirmed >= BLOCK  # the limit was reached mid-run, not at the start
    assert "Traceback" not in err
    assert f"[Errno 27] File too large; {on_disk} ticks are on disk" in err and "trials repair" in err
    info = load_trial_info(trial_dir)
    assert info.stop_reason.startswith(f"record write failed after {on_disk} ticks on disk: [Errno 27]")
    assert info.ticks_recorded == on_disk
    result = repair_trial(trial_dir)
    data = read_record(trial_dir / RECORD_FILE)
    assert result.repaired and data.complete and result.ticks == on_disk
    assert_ticks_equal(data.ticks, ticks[:on_disk])  # every flushed tick, exactly
    assert json.loads((trial_dir / "trial.json").read_text())["stop_reason"] == info.stop_reason
