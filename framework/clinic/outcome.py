"""A trial's outcome for its database row, from ticks or from its record.

The numbers are the run summary's (``prosthesis run --json`` ``walking``): steps count
both legs (every debounced domain change), the knee RMSE pools every complete step cycle
after the two warm-up cycles, falls are the record's ``fall`` events.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from framework.clinic.db import TrialOutcome, utc_now
from framework.trial.scoring import debounce_domain, min_run_ticks, score_arrays

#: every complete cycle after warm-up, as the run summary scores
ALL_CYCLES = 1 << 30


def count_domain_changes(t_s: np.ndarray, domain: np.ndarray) -> int:
    """Steps of both legs: debounced stance <-> non-stance changes (for arrays without the
    loop's own count)."""
    if len(domain) < 2:
        return 0
    d = debounce_domain(np.asarray(domain), min_run_ticks(np.asarray(t_s)))
    return int(np.count_nonzero(np.diff(d)))


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


def outcome_from_arrays(t_s: np.ndarray, domain: np.ndarray, knee: np.ndarray,
                        desired: np.ndarray, events: list[dict[str, Any]], *, stop_reason: str,
                        stop_utc: str | None = None, steps: int | None = None) -> TrialOutcome:
    """``steps``: the loop's own count (the ticks' ``steps``) when known."""
    n = len(t_s)
    if n >= 2:
        score = score_arrays(t_s, domain, knee, desired, n_cycles=ALL_CYCLES)
        stance, swing, cycles = score.stance_rmse_rad, score.swing_rmse_rad, score.cycles_scored
    else:
        stance = swing = float("nan")
        cycles = 0
    falls = sum(1 for e in events if e.get("kind") == "fall")
    return TrialOutcome(stop_utc=stop_utc or utc_now(), stop_reason=stop_reason,
                        steps=count_domain_changes(t_s, domain) if steps is None else steps, knee_rmse_stance=_finite(stance),
                        knee_rmse_swing=_finite(swing), cycles_scored=cycles, falls=falls,
                        events=events, ticks=n)


def outcome_from_ticks(ticks: np.ndarray, events: list[dict[str, Any]], *, stop_reason: str,
                       stop_utc: str | None = None) -> TrialOutcome:
    return outcome_from_arrays(ticks["t_s"], ticks["domain"], ticks["joint_pos_rad"][:, 0],
                               ticks["desired_rad"][:, 0], events, stop_reason=stop_reason,
                               stop_utc=stop_utc,
                               steps=int(ticks["steps"].max()) if len(ticks) else 0)


def outcome_from_record(trial_dir: Path, *, reason: str) -> TrialOutcome:
    """The outcome of a trial from its record (a crashed one reads up to its last chunk).
    The stop time is the wall clock of the last recorded tick."""
    from framework.trial.mcap_io import read_record
    from framework.trial.model import RECORD_FILE

    data = read_record(trial_dir / RECORD_FILE)
    stop = None
    if len(data.ticks):
        wall_ns = int(data.ticks["wall_ns"][-1])
        stop = datetime.fromtimestamp(wall_ns / 1e9, UTC).isoformat(timespec="milliseconds")
    return outcome_from_ticks(data.ticks, data.events, stop_reason=reason, stop_utc=stop)


class TickAccumulator:
    """The few per-tick columns a trial's outcome needs, kept as the recorder writes ticks
    (17 bytes a tick: an hour at 1 kHz is 61 MB)."""

    def __init__(self) -> None:
        self._t: list[np.ndarray] = []
        self._domain: list[np.ndarray] = []
        self._knee: list[np.ndarray] = []
        self._desired: list[np.ndarray] = []
        self.steps = 0
        self.count = 0

    def add(self, block: np.ndarray) -> None:
        if len(block) == 0:
            return
        self._t.append(np.array(block["t_s"], dtype=np.float64))
        self._domain.append(np.array(block["domain"], dtype=np.uint8))
        self._knee.append(np.array(block["joint_pos_rad"][:, 0], dtype=np.float32))
        self._desired.append(np.array(block["desired_rad"][:, 0], dtype=np.float32))
        self.steps = max(self.steps, int(block["steps"].max()))
        self.count += len(block)

    def outcome(self, events: list[dict[str, Any]], *, stop_reason: str) -> TrialOutcome:
        def cat(parts: list[np.ndarray], dtype: Any) -> np.ndarray:
            return np.concatenate(parts) if parts else np.empty(0, dtype=dtype)

        t = cat(self._t, np.float64)
        order = np.argsort(t, kind="stable")  # a catch-up after loss may interleave blocks
        return outcome_from_arrays(t[order], cat(self._domain, np.uint8)[order],
                                   cat(self._knee, np.float32)[order].astype(np.float64),
                                   cat(self._desired, np.float32)[order].astype(np.float64),
                                   events, stop_reason=stop_reason, steps=self.steps)
