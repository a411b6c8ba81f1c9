"""``dashboard:`` section (owned by ``dashboard/``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from framework.config.base import StrictModel


class DashboardUser(StrictModel):
    name: str
    role: Literal["viewer", "operator"]
    token_sha256: str | None = Field(None, description="hex SHA-256 of the bearer token")
    password_hash: str | None = Field(None, description="argon2 hash for password login")


class DashboardConfig(StrictModel):
    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = Field(8080, ge=0, le=65535)
    viser_port: int = Field(0, ge=0, le=65535, description="internal, 127.0.0.1 only; 0 = pick")
    publish_hz: float = Field(25.0, ge=1.0, le=60.0)
    users: list[DashboardUser] = Field(default_factory=list)
