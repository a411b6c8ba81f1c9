"""Step-cycle scoring shared by the report, the evaluation and the run summary.

A step cycle runs from one prosthesis foot strike (domain non-stance -> stance)
to the next. The first ``warmup_cycles`` complete cycles are skipped, then
``n_cycles`` (11, as in the paper) are scored: knee tracking RMSE
``joint_pos_rad[0] - desired_rad[0]`` pooled over the stance samples and over
the non-stance (swing) samples of those cycles.
"""

from __future__ import annotations

import itertools
import math
import warnings
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from framework.signals import Domain

STANCE = int(Domain.STANCE)
SWING = int(Domain.NON_STANCE)
PAPER_CYCLES = 11
DEFAULT_WARMUP_CYCLES = 2


class ScoringError(ValueError):
    """The record cannot be scored (wrong shape, no step cycles...)."""


@dataclass(frozen=True)
class StepCycle:
    """Indices into the tick array: ``[start, swing_start)`` stance, ``[swing_start, end)`` swing."""

    start: int
    swing_start: int
    end: int


@dataclass(frozen=True)
class TrackingScore:
    stance_rmse_rad: float
    swing_rmse_rad: float
    cycles_scored: int
    cycles_total: int
    steps: int
    warmup_cycles: int
    #: loop clock of the first and last scored sample
    t_start_s: float
    t_end_s: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


#: A domain shorter than this is a contact blip (a scuffing toe in swing), not a step.
MIN_DOMAIN_S = 0.1


def debounce_domain(domain: np.ndarray, min_run: int) -> np.ndarray:
    """Merge runs shorter than ``min_run`` ticks into the run before them."""
    d = np.asarray(domain).astype(np.int64).copy()
    if min_run <= 1 or d.size == 0:
        return d
    changes = np.flatnonzero(np.diff(d)) + 1
    starts = np.concatenate([[0], changes])
    ends = np.concatenate([changes, [d.size]])
    for start, end in zip(starts.tolist(), ends.tolist(), strict=True):
        if start > 0 and end - start < min_run:
            d[start:end] = d[start - 1]
    return d


def min_run_ticks(t_s: np.ndarray, min_domain_s: float = MIN_DOMAIN_S) -> int:
    """``min_domain_s`` in ticks of the record's own rate."""
    dt = np.diff(np.asarray(t_s, dtype=np.float64))
    dt = dt[np.isfinite(dt) & (dt > 0)]
    return max(1, round(min_domain_s / float(np.median(dt)))) if dt.size else 1


def step_cycles(domain: np.ndarray, min_run: int = 1) -> list[StepCycle]:
    """Complete step cycles found in a domain sequence (0 stance, 1 swing), after
    merging domains shorter than ``min_run`` ticks into their predecessor."""
    d = np.asarray(domain).astype(np.int64)
    if d.ndim != 1:
        raise ScoringError(f"domain must be one-dimensional, got shape {d.shape}")
    d = debounce_domain(d, min_run)
    strikes = np.flatnonzero((d[1:] == STANCE) & (d[:-1] == SWING)) + 1
    cycles = []
    for start, end in itertools.pairwise(strikes.tolist()):
        lift = np.flatnonzero(d[start:end] == SWING)
        if lift.size == 0:
            continue  # a strike without swing in between is sensor chatter, not a step
        cycles.append(StepCycle(int(start), int(start + lift[0]), int(end)))
    return cycles


class StepCounter:
    """Steps counted online, one domain sample at a time: the one implementation
    behind the loop's live ``steps``, its summary and :func:`count_steps`.

    A domain counts once it has lasted ``min_run`` samples (shorter runs are
    contact blips merged into the domain before them, as :func:`debounce_domain`
    does; the first sample's domain is the initial state). ``strikes`` counts confirmed non-stance -> stance changes (this foot's
    strikes); ``steps`` counts both legs, as cadence does: each confirmed change
    is a foot strike (this foot's at stance start, the other foot's, which
    precedes lift-off, at swing start).
    """

    __slots__ = ("_confirmed", "_current", "_run", "min_run", "steps", "strikes")

    def __init__(self, min_run: int = 1) -> None:
        self.min_run = max(1, int(min_run))
        self.steps = 0
        self.strikes = 0
        self._confirmed = -1
        self._current = -1
        self._run = 0

    def update(self, domain: int) -> None:
        if domain != self._current:
            self._current, self._run = domain, 0
        self._run += 1
        if self._confirmed < 0:  # the first domain is the initial state, however short
            self._confirmed = domain
        elif domain != self._confirmed and self._run >= self.min_run:
            self.steps += 1
            if domain == STANCE and self._confirmed == SWING:
                self.strikes += 1
            self._confirmed = domain


def count_steps(domain: np.ndarray, min_run: int = 1) -> int:
    """Foot strikes (non-stance -> stance transitions) after debouncing."""
    counter = StepCounter(min_run)
    for value in np.asarray(domain).astype(np.int64).tolist():
        counter.update(value)
    return counter.strikes


def _rmse(errors: np.ndarray) -> float:
    finite = errors[np.isfinite(errors)]
    return float(np.sqrt(np.mean(finite**2))) if finite.size else float("nan")


def score_arrays(t_s: np.ndarray, domain: np.ndarray, knee_rad: np.ndarray,
                 desired_rad: np.ndarray, warmup_cycles: int = DEFAULT_WARMUP_CYCLES,
                 n_cycles: int = PAPER_CYCLES, min_domain_s: float = MIN_DOMAIN_S) -> TrackingScore:
    """Score knee tracking from per-tick arrays (any source: record, loop, replay)."""
    arrays = [np.asarray(a) for a in (t_s, domain, knee_rad, desired_rad)]
    if len({a.shape for a in arrays}) != 1 or arrays[0].ndim != 1:
        raise ScoringError("t_s, domain, knee and desired must be 1-D arrays of one length, got "
                           + ", ".join(str(a.shape) for a in arrays))
    if warmup_cycles < 0 or n_cycles < 1:
        raise ScoringError(f"need warmup_cycles >= 0 and n_cycles >= 1, got {warmup_cycles}, {n_cycles}")
    t, dom, knee, desired = arrays
    min_run = min_run_ticks(t, min_domain_s)
    cycles = step_cycles(dom, min_run)
    scored = cycles[warmup_cycles:warmup_cycles + n_cycles]
    error = knee.astype(np.float64) - desired.astype(np.float64)
    if not scored:
        return TrackingScore(float("nan"), float("nan"), 0, len(cycles), count_steps(dom, min_run),
                             warmup_cycles, float("nan"), float("nan"))
    stance = np.concatenate([error[c.start:c.swing_start] for c in scored])
    swing = np.concatenate([error[c.swing_start:c.end] for c in scored])
    return TrackingScore(_rmse(stance), _rmse(swing), len(scored), len(cycles), count_steps(dom, min_run),
                         warmup_cycles, float(t[scored[0].start]), float(t[scored[-1].end - 1]))


def score_ticks(ticks: np.ndarray, warmup_cycles: int = DEFAULT_WARMUP_CYCLES,
                n_cycles: int = PAPER_CYCLES) -> TrackingScore:
    """Score a ``TICK_DTYPE`` array (a record read back, or the loop's own ticks)."""
    return score_arrays(ticks["t_s"], ticks["domain"], ticks["joint_pos_rad"][:, 0],
                        ticks["desired_rad"][:, 0], warmup_cycles, n_cycles)


def scored_cycles(ticks: np.ndarray, warmup_cycles: int = DEFAULT_WARMUP_CYCLES,
                  n_cycles: int = PAPER_CYCLES) -> list[StepCycle]:
    cycles = step_cycles(ticks["domain"], min_run_ticks(ticks["t_s"]))
    return cycles[warmup_cycles:warmup_cycles + n_cycles]


@dataclass(frozen=True)
class DomainProfile:
    """Mean and standard deviation over step cycles of one signal against tau."""

    tau: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    cycles: int


def resample_spans(phase: np.ndarray, values: np.ndarray, spans: list[tuple[int, int]],
                   n_grid: int = 101, mask: np.ndarray | None = None) -> np.ndarray:
    """One row per ``[start, end)`` span: ``values`` against ``phase`` on a tau grid (NaN
    outside); samples where ``mask`` is False are left out."""
    grid = np.linspace(0.0, 1.0, n_grid)
    rows = []
    for start, end in spans:
        tau = np.asarray(phase[start:end], dtype=np.float64)
        val = np.asarray(values[start:end], dtype=np.float64)
        keep = np.isfinite(tau) & np.isfinite(val)
        if mask is not None:
            keep &= np.asarray(mask[start:end], dtype=bool)
        if np.count_nonzero(keep) < 2:
            continue
        order = np.argsort(tau[keep], kind="stable")
        rows.append(np.interp(grid, tau[keep][order], val[keep][order], left=np.nan, right=np.nan))
    return np.vstack(rows) if rows else np.empty((0, n_grid))


def profile_of(rows: np.ndarray) -> DomainProfile:
    """Mean and std over the rows of a resampled stack."""
    grid = np.linspace(0.0, 1.0, rows.shape[1])
    if rows.shape[0] == 0:
        nan = np.full(rows.shape[1], np.nan)
        return DomainProfile(grid, nan, nan.copy(), 0)
    with warnings.catch_warnings():
        # A grid point no cycle reaches is NaN, not an error.
        warnings.simplefilter("ignore", RuntimeWarning)
        return DomainProfile(grid, np.nanmean(rows, axis=0), np.nanstd(rows, axis=0), rows.shape[0])


def domain_profile(phase: np.ndarray, values: np.ndarray, spans: list[tuple[int, int]],
                   n_grid: int = 101, mask: np.ndarray | None = None) -> DomainProfile:
    """Resample ``values`` over ``phase`` in each ``[start, end)`` span onto a tau grid."""
    return profile_of(resample_spans(phase, values, spans, n_grid, mask))


def cycle_profiles(ticks: np.ndarray, values: np.ndarray, cycles: list[StepCycle],
                   n_grid: int = 101) -> dict[int, DomainProfile]:
    """Per domain (stance, swing): mean/std of ``values`` over the cycles, against tau."""
    stance = [(c.start, c.swing_start) for c in cycles]
    swing = [(c.swing_start, c.end) for c in cycles]
    domain = ticks["domain"]
    return {STANCE: domain_profile(ticks["phase"], values, stance, n_grid, domain == STANCE),
            SWING: domain_profile(ticks["phase"], values, swing, n_grid, domain == SWING)}


@dataclass(frozen=True)
class TrialResult:
    """What one trial brings to a table cell."""

    stance_rmse_rad: float
    swing_rmse_rad: float
    cycles_scored: int
    falls: int
    steps: int
    seed: int
    error: str = ""


def trial_complete(result: TrialResult, scored_cycles: int) -> bool:
    """A trial counts only if it walked all its scored cycles without a fall or an error.

    A trial that fell has scored at most the cycles before the fall: its RMSE describes
    the strides the controller managed, not the walk, so averaging it into a cell would
    hide the fall (issue 12: "Force Est 0.1659 +- 0.0000" was one trial)."""
    return (not result.error and result.falls == 0 and result.cycles_scored >= scored_cycles
            and math.isfinite(result.stance_rmse_rad) and math.isfinite(result.swing_rmse_rad))


def _mean_std(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "std": None}
    std = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
    return {"mean": float(np.mean(values)), "std": std}


def aggregate_cell(results: list[TrialResult], scored_cycles: int) -> dict[str, Any]:
    """Cell statistics: RMSE mean and sample std over *complete* trials only; counts of
    trials, complete trials, scored cycles (of complete trials) and falls over all."""
    complete = [r for r in results if trial_complete(r, scored_cycles)]
    return {
        "stance_rmse_rad": _mean_std([r.stance_rmse_rad for r in complete]),
        "swing_rmse_rad": _mean_std([r.swing_rmse_rad for r in complete]),
        "steps": min((r.steps for r in results), default=0),
        "falls": sum(r.falls for r in results),
        "seeds": [r.seed for r in results],
        "trials": len(results),
        "n_complete": len(complete),
        "complete_seeds": [r.seed for r in complete],
        "cycles_scored": sum(r.cycles_scored for r in complete),
    }


def falls_in(summary: dict[str, Any]) -> int:
    """Falls of a run: the stop requests of kind ``fall`` in its summary."""
    return sum(1 for r in summary.get("stop_requests", ()) if r.get("kind") == "fall")
