"""Shared building blocks for config models."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class StrictModel(BaseModel):
    """Unknown keys are errors; configs are immutable once loaded; no float may be
    inf or NaN unless its field says so (``Field(..., allow_inf_nan=True)``)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class PluginSpec(StrictModel):
    """A plugin chosen by registered name, with its own parameters.

    ``params`` is validated in a second phase by the plugin's own ``Config``
    model (see :func:`framework.config.loader.validate_plugins`).
    """

    type: str = Field(min_length=1, description="registered plugin name")
    params: dict[str, Any] = Field(default_factory=dict)


def bounded(default: float, ge: float | None = None, le: float | None = None,
            description: str = "") -> Any:
    """A float field whose bounds the dashboard may use for live gain changes."""
    return Field(default, ge=ge, le=le, description=description,
                 json_schema_extra={"tunable": True})
