"""What the driver side and the emulator process agree on, as typed models.

The parent (:func:`hal.build.open_emulated`) sends an :class:`EmulatorLayout`
to the child (:mod:`hal.emulators.process`) as JSON; the child answers with
:class:`EmulatorPorts`, the addresses the drivers open. Both sides import these
models, so a field added on one side and not the other fails validation at
start, naming the field, instead of a ``KeyError`` in the child.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class LoadCellLayout(_Strict):
    """The SRI frame layout and command bytes the driver is configured with."""

    layout: Literal["m8128", "m8123b2"]
    request_id: int = Field(ge=0, le=0x7FF)
    data_id: int = Field(ge=0, le=0x7FF)
    request: list[int]
    stream_start: list[int]
    stream_stop: list[int]


class EmulatorLayout(_Strict):
    """Which emulators the child runs and how the drivers reach them."""

    drives: dict[str, int] = Field(description="joint -> CANopen node id")
    insole_port: int = Field(ge=1, le=65535, description="UDP port the insole driver listens on")
    link: Literal["pty", "tcp"] = Field("tcp", description="the Yost serial link (pyserial: pty or TCP)")
    can_link: Literal["pty", "tcp", "unix"] = Field(
        "tcp", description="the SLCAN adapters' link (our SLCAN bus also opens unix:// sockets)")
    load_cell: LoadCellLayout
    # Where the insole sender finds the HMAC key the driver checks (never the key itself:
    # the layout is passed as JSON on the child's command pipe). Both None: unsigned frames.
    insole_hmac_key_file: str | None = None
    insole_hmac_key_env: str | None = None


class EmulatorPorts(_Strict):
    """Addresses the child's transports listen on (tty paths, socket:// or unix:// URLs)."""

    drives: str
    load_cell: str
    imu: str
