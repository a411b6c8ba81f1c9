"""Request and response bodies of the REST API (these make the OpenAPI schema)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

_TEXT = r"^[^\x00-\x1f\x7f]*$"  # printable: a note lands in a fixed-size event record


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ErrorBody(BaseModel):
    detail: str = Field(description="what is wrong, naming the field or permission")


class LoginRequest(Strict):
    """Either a bearer token, or a user name and password."""

    token: str | None = Field(None, min_length=1, max_length=256)
    username: str | None = Field(None, min_length=1, max_length=24)
    password: str | None = Field(None, min_length=1, max_length=256)

    @model_validator(mode="after")
    def _one_way(self) -> LoginRequest:
        by_password = self.username is not None and self.password is not None
        if (self.token is None) == (not by_password):
            raise ValueError("give either 'token', or both 'username' and 'password'")
        return self


class WhoAmI(BaseModel):
    name: str
    role: Literal["viewer", "operator"]


class LoginResponse(WhoAmI):
    session: str = Field(description="session id (also set as the pc_session cookie)")


class SwapRequest(Strict):
    type: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:-]+$",
                      description="registered controller name configured for this slot")


class ParamsRequest(Strict):
    params: dict[str, float] = Field(min_length=1, max_length=32,
                                     description="gain name -> value, within the Config's bounds")


class MarkRequest(Strict):
    note: str = Field(min_length=1, max_length=160, pattern=_TEXT)


class TrialMetaRequest(Strict):
    """Subject and trial fields; at least one."""

    subject: str | None = Field(None, min_length=1, max_length=40, pattern=_TEXT)
    operator: str | None = Field(None, min_length=1, max_length=40, pattern=_TEXT)
    site: str | None = Field(None, max_length=40, pattern=_TEXT)
    condition: str | None = Field(None, max_length=40, pattern=_TEXT)
    notes: str | None = Field(None, max_length=160, pattern=_TEXT)

    @model_validator(mode="after")
    def _not_empty(self) -> TrialMetaRequest:
        if not self.model_dump(exclude_none=True):
            raise ValueError("give at least one of subject, operator, site, condition, notes")
        return self


class CommandStatus(BaseModel):
    id: str
    cmd: str
    who: str
    status: Literal["sent", "applied", "rejected", "unanswered"]
    detail: str = ""
    answered_tick: int | None = None
    args: dict[str, Any] = Field(default_factory=dict)


class TunableInfo(BaseModel):
    name: str
    kind: str
    minimum: float | None
    maximum: float | None
    exclusive_minimum: float | None
    exclusive_maximum: float | None
    description: str


class CandidateModel(BaseModel):
    type: str
    params: dict[str, Any]
    tunables: list[TunableInfo]


class SlotInfo(BaseModel):
    slot: str
    active: str
    fallback_active: bool
    candidates: list[CandidateModel]


class StateBody(BaseModel):
    """``GET /api/state``: loop, latest tick summary, controllers, devices, trial, events."""

    model_config = ConfigDict(extra="allow")
    loop: dict[str, Any]
    tick: dict[str, Any] | None
    controllers: dict[str, dict[str, Any]]
    devices: list[dict[str, Any]]
    trial: dict[str, Any]
    events: list[dict[str, Any]]
    alerts: list[dict[str, str]] = Field(default_factory=list,
                                         description="standing alerts (e.g. recorder lost), kind and detail")
    frame: int
