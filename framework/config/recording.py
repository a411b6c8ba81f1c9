"""``recording:`` and ``trial:`` sections (owned by the trial recorder)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from framework.config.base import StrictModel


class RecordingConfig(StrictModel):
    enabled: bool = False
    dir: str = "trials"
    flush_interval_s: float = Field(0.5, gt=0.0, le=1.0, description="crash-safety horizon")
    required: bool = Field(False, description="refuse to start without a working recorder")
    on_recorder_loss: Literal["continue", "estop", "stop"] = Field(
        "estop", description="with required: what the loop does when the recorder dies")


class TrialMeta(StrictModel):
    operator: str = "unknown"
    site: str = ""
    notes: str = ""
