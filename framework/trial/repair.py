"""Making a crash-cut trial record whole, so any MCAP reader opens it.

The recorder flushes complete chunks every ``flush_interval_s``; a process killed
between flushes leaves a file without summary or footer, which the ``mcap``
library's standard ``make_reader`` refuses. :func:`repair_trial` rewrites it as
a complete, indexed file from every complete chunk, keeps the cut original
beside it (``record.mcap.crashed``: nothing is thrown away) and notes the repair
in ``trial.json``. ``prosthesis trial repair DIR`` calls it, and every recorded
run first repairs what earlier crashed runs left in its record directory.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

from framework.trial.mcap_io import RecordError, read_record, repair_record
from framework.trial.model import (
    RECORD_FILE,
    TRIAL_FILE,
    TrialError,
    load_trial_info,
    utc_now,
    write_trial_info,
)

log = logging.getLogger(__name__)
CRASHED_SUFFIX = ".crashed"


@dataclass(frozen=True)
class RepairResult:
    trial_dir: Path
    repaired: bool
    ticks: int
    detail: str


def repair_trial(trial_dir: Path) -> RepairResult:
    """Repair ``trial_dir``'s record if it has no footer; a complete record is left alone."""
    record = trial_dir / RECORD_FILE
    if not record.is_file():
        raise TrialError(f"{trial_dir} has no {RECORD_FILE}")
    data = read_record(record)
    if data.complete:
        return RepairResult(trial_dir, False, int(data.ticks.shape[0]), "record is complete")
    crashed = record.with_name(RECORD_FILE + CRASHED_SUFFIX)
    tmp = record.with_name(f".{RECORD_FILE}.repair")
    repaired = repair_record(record, tmp)
    os.replace(record, crashed)
    os.replace(tmp, record)
    detail = (f"repaired {utc_now()}: {repaired.ticks.shape[0]} ticks from complete chunks "
              f"({repaired.error or 'no footer'}); the cut original is {crashed.name}")
    if (trial_dir / TRIAL_FILE).is_file():
        info = load_trial_info(trial_dir)
        if not info.stop_reason:
            info.stop_reason = "crashed (record repaired)"
        info.notes = (info.notes + "\n" if info.notes else "") + detail
        write_trial_info(trial_dir, info)
    return RepairResult(trial_dir, True, int(repaired.ticks.shape[0]), detail)


def repair_crashed_trials(record_root: Path) -> list[RepairResult]:
    """Repair every trial directory below ``record_root`` whose record has no footer."""
    results: list[RepairResult] = []
    if not record_root.is_dir():
        return results
    for record in sorted(record_root.glob(f"*/{RECORD_FILE}")):
        if _still_running(record.parent):
            continue  # another run is writing it right now
        try:
            result = repair_trial(record.parent)
        except (RecordError, TrialError, OSError) as exc:
            log.error("cannot repair %s: %s", record.parent, exc)
            continue
        if result.repaired:
            log.warning("%s", result.detail)
            results.append(result)
    return results


def _still_running(trial_dir: Path) -> bool:
    from framework.telemetry.ring import pid_alive

    try:
        info = load_trial_info(trial_dir)
    except TrialError:
        return False
    pid = int(info.ring.get("pid", 0) or 0)
    return info.stop_utc is None and pid > 0 and pid != os.getpid() and pid_alive(pid)
