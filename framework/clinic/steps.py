"""Per-step metrics of a running trial, from the ticks as they arrive.

A step cycle runs from a foot strike of the prosthesis (non-stance -> stance) to the
next one, with domain blips shorter than ``MIN_DOMAIN_S`` merged (the scoring's rule,
applied online with the loop's hysteresis). Per cycle: stance and swing time, cadence
(steps of both legs per minute, ``120 / stride time``), knee RMSE in stance and in
swing, peak knee flexion in stance and in swing.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from framework.trial.scoring import MIN_DOMAIN_S, STANCE, SWING


@dataclass(frozen=True)
class StepMetrics:
    step: int
    t_start_s: float
    stance_s: float
    swing_s: float
    cadence_steps_min: float
    knee_rmse_stance_rad: float
    knee_rmse_swing_rad: float
    peak_knee_stance_rad: float
    peak_knee_swing_rad: float

    def as_dict(self) -> dict[str, Any]:
        return {k: (v if not isinstance(v, float) or math.isfinite(v) else None)
                for k, v in asdict(self).items()}


def _rmse(err: list[float]) -> float:
    finite = [e for e in err if math.isfinite(e)]
    return math.sqrt(sum(e * e for e in finite) / len(finite)) if finite else float("nan")


def _peak(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return max(finite) if finite else float("nan")


class StepTracker:
    """Feed tick blocks in order; completed cycles accumulate in ``steps``."""

    def __init__(self, min_domain_s: float = MIN_DOMAIN_S, keep: int = 500) -> None:
        self.min_domain_s = min_domain_s
        self.keep = keep
        self.steps: list[StepMetrics] = []
        self.count = 0
        self.loop_steps = 0
        self._raw = -1
        self._raw_since = 0.0
        self._confirmed = -1
        self._cycle_start: float | None = None
        self._swing_start: float | None = None
        # samples of the current cycle with the domain they were confirmed into
        self._samples: list[tuple[float, int, float, float]] = []

    def add(self, block: np.ndarray) -> list[StepMetrics]:
        new: list[StepMetrics] = []
        if len(block) == 0:
            return new
        self.loop_steps = max(self.loop_steps, int(block["steps"].max()))
        t_all = block["t_s"].tolist()
        d_all = block["domain"].tolist()
        knee = block["joint_pos_rad"][:, 0].tolist()
        desired = block["desired_rad"][:, 0].tolist()
        for t, d, q, qd in zip(t_all, d_all, knee, desired, strict=True):
            d = int(d)
            if d != self._raw:
                self._raw, self._raw_since = d, t
            if d != self._confirmed and t - self._raw_since >= self.min_domain_s - 1e-9:
                # the change dates from when the new domain began
                previous, self._confirmed = self._confirmed, d
                if d == STANCE and previous == SWING:
                    done = self._close(self._raw_since)
                    if done is not None:
                        new.append(done)
                    self._cycle_start, self._swing_start = self._raw_since, None
                    self._samples = [s for s in self._samples if s[0] >= self._raw_since]
                elif d == SWING and self._cycle_start is not None:
                    self._swing_start = self._raw_since
            self._samples.append((t, d, q, qd))
            if self._cycle_start is None and len(self._samples) > 4096:
                # before the first strike: keep enough to cover the debounce window
                self._samples = [x for x in self._samples if x[0] >= t - 2 * self.min_domain_s]
        return new

    def _close(self, end: float) -> StepMetrics | None:
        if self._cycle_start is None or self._swing_start is None:
            return None
        start, lift = self._cycle_start, self._swing_start
        stance = [(q, qd) for t, _, q, qd in self._samples if start <= t < lift]
        swing = [(q, qd) for t, _, q, qd in self._samples if lift <= t < end]
        self.count += 1
        stride = end - start
        metrics = StepMetrics(
            step=self.count, t_start_s=start, stance_s=lift - start, swing_s=end - lift,
            cadence_steps_min=120.0 / stride if stride > 0 else float("nan"),
            knee_rmse_stance_rad=_rmse([q - qd for q, qd in stance]),
            knee_rmse_swing_rad=_rmse([q - qd for q, qd in swing]),
            peak_knee_stance_rad=_peak([q for q, _ in stance]),
            peak_knee_swing_rad=_peak([q for q, _ in swing]))
        self.steps.append(metrics)
        del self.steps[:-self.keep]
        return metrics
