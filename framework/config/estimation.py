"""``estimation:`` section (owned by framework/estimation.py)."""

from __future__ import annotations

from pydantic import Field

from framework.config.base import StrictModel


class EstimationConfig(StrictModel):
    insole_sigma_cells: float = Field(1.0, ge=0.0, le=5.0, description="Gaussian spatial smoothing, in cells")
    insole_window: int = Field(3, ge=1, le=50, description="moving average over insole scans")
    force_estimator_window: int = Field(30, ge=1, le=500, description="socket-force estimator window (ticks)")
    contact_on_n: float = Field(80.0, gt=0.0, description="foot strike above this insole force")
    contact_off_n: float = Field(40.0, gt=0.0, description="lift-off below this insole force")
