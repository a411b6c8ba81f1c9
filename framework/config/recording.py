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
    database: str = Field("", description="SQLAlchemy URL of the trial database (e.g. "
                          "postgresql+psycopg://host/clinic); empty: PROSTHESIS_DATABASE_URL, "
                          "else SQLite clinic.sqlite in the trial directory")
    database_enabled: bool = Field(True, description="register recorded trials in the database")


class TrialMeta(StrictModel):
    operator: str = "unknown"
    site: str = ""
    notes: str = ""
    subject_id: str = Field("", description="the subject's pseudonymous id in the trial "
                            "database; empty: the subject file's name")
    study_id: str = Field("", description="blinded study this trial belongs to")
    study_block: int = Field(0, ge=0, description="block number within the study")
    study_code: str = Field("", description="blinding code of the block's controller (A, B, ...)")
