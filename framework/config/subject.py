"""Subject file schema (``configs/subjects/*.yaml``)."""

from __future__ import annotations

from pydantic import Field

from framework.config.base import StrictModel


class SubjectSpec(StrictModel):
    name: str
    height_m: float = Field(gt=0.5, lt=2.5)
    mass_kg: float = Field(gt=10.0, lt=250.0)
    walking_speed_m_s: float = Field(0.8, gt=0.0, lt=3.0)
    cadence_steps_min: float = Field(90.0, gt=20.0, lt=200.0)
    stride_time_cv: float = Field(0.02, ge=0.0, lt=0.5, description="coefficient of variation")
    thigh_angle_sd_deg: float = Field(1.5, ge=0.0, lt=20.0)
    notes: str = ""

    @property
    def stride_time_s(self) -> float:
        """One stride is two steps."""
        return 120.0 / self.cadence_steps_min
