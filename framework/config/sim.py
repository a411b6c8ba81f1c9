"""``sim:`` section: the simulated world (owned by ``hal/sim``)."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from framework.config.base import PluginSpec, StrictModel


class SimConfig(StrictModel):
    terrain: str = Field("rubber_floor", description="terrain preset name or YAML path")
    seed: int = 0
    plant_rate_hz: float = Field(2000.0, ge=500.0, le=20000.0)
    model_perturbation: float = Field(0.03, ge=0.0, le=0.5,
                                      description="relative spread of plant parameters vs the model")
    human: PluginSpec = Field(default_factory=lambda: PluginSpec(type="scripted"))
    sensors: dict[str, Any] = Field(default_factory=dict)
