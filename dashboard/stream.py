"""``/ws/telemetry`` encoding: decimated tick records, changed fields only.

Protocol (one WebSocket message per frame):

1. ``hello``: ``{"type": "hello", "format", "hz", "fields": {name: {"dtype", "shape"}},
   "metadata"}``: the field table, sent once.
2. ``frame``: ``{"type": "frame", "frame", "status", "recv_wall_ns", "seq", "wall_ns",
   "changed": {name: value}, "events": [...]}``. Only fields that changed since the
   previous frame sent to this client are present; the others keep their value.

In msgpack (binary WebSocket messages) array values are raw little-endian bytes
of the dtype and shape announced in ``hello``; scalars are numbers. In JSON
(text messages, ``?format=json``) arrays are nested lists and NaN is null.
"""

from __future__ import annotations

import json
import math
from typing import Any

import msgpack
import numpy as np

from dashboard.source import Frame
from framework.telemetry import TICK_DTYPE

FIELDS: tuple[str, ...] = tuple(TICK_DTYPE.names or ())


class StreamError(ValueError):
    pass


def parse_fields(text: str | None) -> tuple[str, ...]:
    if not text:
        return FIELDS
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in FIELDS]
    if unknown:
        raise StreamError(f"unknown fields: {', '.join(unknown)}")
    return names


def field_table(fields: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    out = {}
    for name in fields:
        dt, _ = TICK_DTYPE.fields[name][:2]  # type: ignore[index]
        base = dt.base if dt.shape else dt
        out[name] = {"dtype": base.newbyteorder("<").str, "shape": list(dt.shape)}
    return out


def _json_value(value: np.ndarray) -> Any:
    if value.shape:
        return [_json_value(v) for v in value]
    item = value.item()
    if isinstance(item, float) and not math.isfinite(item):
        return None
    return item


class StreamEncoder:
    """Per-client state: what was last sent, in which format."""

    def __init__(self, fields: tuple[str, ...], fmt: str, hz: float) -> None:
        if fmt not in ("msgpack", "json"):
            raise StreamError("format must be 'msgpack' or 'json'")
        self.fields = fields
        self.fmt = fmt
        self.hz = hz
        self._last: dict[str, np.ndarray] = {}
        self._last_status = ""

    def hello(self, metadata: dict[str, Any]) -> bytes | str:
        return self._encode({"type": "hello", "format": self.fmt, "hz": self.hz,
                             "fields": field_table(self.fields), "metadata": metadata})

    def frame(self, frame: Frame, held_events: list[dict[str, Any]] | None = None
              ) -> bytes | str | None:
        """Encode ``frame``; ``held_events`` are events of frames skipped by decimation."""
        events = [*(held_events or []), *frame.new_events]
        tick = frame.tick
        changed: dict[str, Any] = {}
        if tick is not None:
            for name in self.fields:
                value = np.asarray(tick[name])
                old = self._last.get(name)
                if old is not None and np.array_equal(old, value, equal_nan=value.dtype.kind == "f"):
                    continue
                self._last[name] = value.copy()
                changed[name] = self._value(value)
        status = frame.status.value
        if not changed and not events and status == self._last_status:
            return None  # nothing new: send nothing
        self._last_status = status
        msg = {"type": "frame", "frame": frame.number, "status": status,
               "seq": int(tick["seq"]) if tick is not None else None,
               "wall_ns": int(tick["wall_ns"]) if tick is not None else None,
               "changed": changed, "events": events}
        return self._encode(msg)

    def _value(self, value: np.ndarray) -> Any:
        if self.fmt == "json":
            return _json_value(value)
        if value.shape:
            return np.ascontiguousarray(value, dtype=value.dtype.newbyteorder("<")).tobytes()
        return value.item()

    def _encode(self, msg: dict[str, Any]) -> bytes | str:
        if self.fmt == "json":
            return json.dumps(msg, allow_nan=False, default=str)
        packed: bytes = msgpack.packb(msg, use_bin_type=True)
        return packed


def decode_array(raw: bytes, spec: dict[str, Any]) -> np.ndarray:
    """Client-side helper: bytes from a msgpack frame back to an array."""
    return np.frombuffer(raw, dtype=np.dtype(spec["dtype"])).reshape(spec["shape"])
