"""Telemetry: shared-memory rings (ticks, events) and the command mailbox."""

from __future__ import annotations

from typing import Any

import numpy as np

from framework.telemetry.mailbox import Command, MailboxClient, MailboxError, MailboxServer
from framework.telemetry.record import EVENT_DTYPE, STAGES, TICK_DTYPE, empty_tick
from framework.telemetry.ring import ReadResult, RingError, RingReader, RingWriter


def tick_ring_name(name: str) -> str:
    return f"{name}.ticks"


def event_ring_name(name: str) -> str:
    return f"{name}.events"


class TelemetryWriter:
    """The loop's side: tick ring, event ring. Never blocks."""

    def __init__(self, name: str, capacity: int, metadata: dict[str, Any]) -> None:
        self.name = name
        self.ticks = RingWriter(tick_ring_name(name), TICK_DTYPE, capacity, metadata)
        self.events = RingWriter(event_ring_name(name), EVENT_DTYPE, 4096, {})
        self._event = np.zeros((), dtype=EVENT_DTYPE)

    def event(self, t_s: float, tick_seq: int, kind: str, source: str, detail: str, wall_ns: int,
              ref: str = "") -> int:
        rec = self._event
        rec["seq"] = self.events.write_seq
        rec["t_s"] = t_s
        rec["tick_seq"] = tick_seq
        rec["wall_ns"] = wall_ns
        rec["kind"] = kind.encode()[:32]
        rec["source"] = source.encode()[:32]
        rec["detail"] = detail.encode()[:192]
        rec["ref"] = ref.encode()[:40]
        return self.events.publish(rec)

    def close(self) -> None:
        self.ticks.close()
        self.events.close()


class TelemetryReader:
    """A reader process's side (recorder, dashboard)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.ticks = RingReader(tick_ring_name(name), TICK_DTYPE)
        self.events = RingReader(event_ring_name(name), EVENT_DTYPE)

    @property
    def metadata(self) -> dict[str, Any]:
        return self.ticks.metadata()

    def close(self) -> None:
        self.ticks.close()
        self.events.close()


def decode_event(rec: np.ndarray) -> dict[str, Any]:
    return {
        "seq": int(rec["seq"]), "t": float(rec["t_s"]), "tick_seq": int(rec["tick_seq"]),
        "wall_ns": int(rec["wall_ns"]),
        "kind": bytes(rec["kind"]).decode(errors="replace"),
        "source": bytes(rec["source"]).decode(errors="replace"),
        "detail": bytes(rec["detail"]).decode(errors="replace"),
        "ref": bytes(rec["ref"]).decode(errors="replace") if "ref" in (rec.dtype.names or ()) else "",
    }


__all__ = [
    "EVENT_DTYPE", "STAGES", "TICK_DTYPE", "Command", "MailboxClient", "MailboxError", "MailboxServer",
    "ReadResult", "RingError", "RingReader", "RingWriter", "TelemetryReader", "TelemetryWriter",
    "decode_event", "empty_tick", "event_ring_name", "tick_ring_name",
]
