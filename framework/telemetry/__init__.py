"""Telemetry: shared-memory rings (ticks, events) and the command mailbox."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from pathlib import Path
from typing import Any

import numpy as np

from framework.telemetry.mailbox import (
    Command,
    MailboxClient,
    MailboxError,
    MailboxServer,
    runtime_dir,
)
from framework.telemetry.record import EVENT_DTYPE, STAGES, TICK_DTYPE, empty_tick
from framework.telemetry.ring import ReadResult, RingError, RingReader, RingWriter


def tick_ring_name(name: str) -> str:
    """Segment name of the tick ring of telemetry ``name``: the uid and a random part,
    so another user can neither pre-create it nor guess it (readers find it through
    the index file in the private runtime directory)."""
    return _segment_names(name)["ticks"]


def event_ring_name(name: str) -> str:
    return _segment_names(name)["events"]


def index_path(name: str) -> Path:
    return runtime_dir() / f"{name}.ring"


def _segment_names(name: str) -> dict[str, str]:
    path = index_path(name)
    try:
        st = path.stat()
        if st.st_uid != os.getuid():
            raise RingError(f"{path} is owned by uid {st.st_uid}, not this user: refusing to use it")
        data = json.loads(path.read_text())
        return {"ticks": str(data["ticks"]), "events": str(data["events"]), "pid": str(data.get("pid", 0))}
    except FileNotFoundError:
        raise RingError(f"no telemetry ring named '{name}' (is the control loop running?)") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise RingError(f"{path} is not a telemetry index: {exc}") from None


def reap_dead_rings(include_own: bool = False) -> int:
    """Unlink the segments (and index files) of every producer in this runtime directory
    that has died: a kill -9, a crash or a killed test leaves its rings in /dev/shm, and
    each name is otherwise reclaimed only when that same name runs again (unique names, as
    tests and evaluations use, never are). A reader that still has one mapped keeps its
    mapping. ``include_own``: also this process's (a test session that is done). Returns
    the number of index files reaped."""
    from framework.telemetry.ring import pid_alive, unlink_segment

    reaped = 0
    for path in runtime_dir().glob("*.ring"):
        try:
            data = json.loads(path.read_text())
            pid = int(data.get("pid", 0) or 0)
            segments = (str(data["ticks"]), str(data["events"]))
        except (OSError, ValueError, KeyError, TypeError):
            continue  # being written, or not an index: leave it
        if (pid == os.getpid() and not include_own) or (pid != os.getpid() and pid_alive(pid)):
            continue
        for segment in segments:
            unlink_segment(segment)
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        reaped += 1
    return reaped


def _claim_index(name: str) -> dict[str, str]:
    """New random segment names for ``name``; reclaims the segments of a producer that
    died (kill -9) and refuses a name a live producer holds."""
    from framework.telemetry.ring import pid_alive, unlink_segment

    path = index_path(name)
    reap_dead_rings()
    old: dict[str, str] | None = None
    with contextlib.suppress(RingError):  # no index (or a corrupt one): nothing to reclaim
        old = _segment_names(name)
    if old is not None:
        pid = int(old.get("pid", 0) or 0)
        if pid and pid != os.getpid() and pid_alive(pid):
            raise RingError(f"telemetry name '{name}' is in use by the loop of pid {pid}")
        for key in ("ticks", "events"):
            unlink_segment(old[key])
    tag = f"pc{os.getuid()}_{secrets.token_hex(6)}"
    names = {"ticks": f"{tag}.{name}.ticks", "events": f"{tag}.{name}.events"}
    tmp = path.with_suffix(".ring.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as handle:
        json.dump({**names, "pid": os.getpid()}, handle)
    os.replace(tmp, path)
    return names


class TelemetryWriter:
    """The loop's side: tick ring, event ring. Never blocks."""

    def __init__(self, name: str, capacity: int, metadata: dict[str, Any]) -> None:
        self.name = name
        names = _claim_index(name)
        self.ticks = RingWriter(names["ticks"], TICK_DTYPE, capacity, metadata)
        self.events = RingWriter(names["events"], EVENT_DTYPE, 4096, {})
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
        with contextlib.suppress(FileNotFoundError, RingError):
            if int(_segment_names(self.name).get("pid", 0) or 0) == os.getpid():
                index_path(self.name).unlink()


class TelemetryReader:
    """A reader process's side (recorder, dashboard)."""

    def __init__(self, name: str) -> None:
        self.name = name
        names = _segment_names(name)
        self.ticks = RingReader(names["ticks"], TICK_DTYPE)
        try:
            self.events = RingReader(names["events"], EVENT_DTYPE)
        except RingError:
            self.ticks.close()
            raise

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
    "decode_event", "empty_tick", "event_ring_name", "reap_dead_rings", "tick_ring_name",
]
