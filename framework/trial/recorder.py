"""The recorder process: telemetry ring -> one MCAP file per trial.

Run as ``python -m framework.trial.recorder CONFIG --dir DIR [--set k=v ...]``
(``prosthesis run --record DIR`` spawns it before the loop ticks). Protocol on
stdout, one ``key=value`` line each, flushed:

1. ``trial_dir=<path>`` as soon as the trial directory exists;
2. ``attached=<ring name>`` once it reads the ring (the loop may wait for it);
3. ``summary=<json>`` at the end (ticks, events, lost records, stop reason).

It stops when the producer closes the ring or dies, or on SIGTERM/SIGINT
(after draining what the loop still publishes, up to ``stop_grace_s``).
It never runs in the control process and never slows the loop: it only reads.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from types import FrameType

from framework.clinic.blinding import blind_event, blind_info, secret_names
from framework.clinic.outcome import TickAccumulator
from framework.clinic.registration import TrialRegistration, clinic_trial_info
from framework.config.loader import load_config
from framework.config.models import RunConfig
from framework.telemetry import RingError, TelemetryReader, decode_event
from framework.telemetry.metadata import RunMetadata
from framework.telemetry.ring import pid_alive
from framework.trial.mcap_io import TrialWriter, read_record
from framework.trial.model import (
    RECORD_FILE,
    TrialInfo,
    create_trial_dir,
    utc_now,
    write_trial_info,
)

log = logging.getLogger(__name__)


class RecorderError(Exception):
    """The recorder could not attach to the ring or write its record."""


@dataclass
class RecorderSummary:
    trial_dir: str
    ticks: int
    events: int
    ticks_lost: int
    events_lost: int
    stop_reason: str
    database: str = ""
    database_error: str = ""


class Recorder:
    """Records one trial. ``run()`` blocks until the trial ends or ``stop()``."""

    def __init__(self, config: RunConfig, parent_dir: Path, *, attach_timeout_s: float | None = None,
                 poll_s: float = 0.01, stop_grace_s: float = 1.0) -> None:
        self.config = config
        info = clinic_trial_info(config)
        self.code = config.trial.study_code
        #: controller names a blinded record replaces by the code
        self._secret = secret_names(config) if self.code else []
        if self.code:
            info = blind_info(info, self.code)
            info.config_hash = config_hash_blinded(info)
        self.info: TrialInfo = info
        self.trial_dir = create_trial_dir(parent_dir, self.info)
        self.attach_timeout_s = attach_timeout_s
        self.poll_s = poll_s
        self.stop_grace_s = stop_grace_s
        self._stop = threading.Event()
        self._next_tick = 0
        self._next_event = 0
        self._events_dirty = False
        self.ticks = TickAccumulator()
        self.registration = TrialRegistration(config, self.trial_dir, self.info)

    def stop(self) -> None:
        """Ask ``run()`` to drain and finish (safe from a signal handler)."""
        self._stop.set()

    def attach(self) -> TelemetryReader:
        """Wait for a ring with a live producer (a crashed run may have left a stale one)."""
        name = self.config.telemetry.name
        deadline = None if self.attach_timeout_s is None else time.monotonic() + self.attach_timeout_s
        while True:
            try:
                reader = TelemetryReader(name)
            except RingError:
                reader = None
            if reader is not None:
                if reader.ticks.producer_closed or pid_alive(reader.ticks.producer_pid):
                    return reader
                reader.close()
            if self._stop.is_set():
                raise RecorderError(f"stopped before telemetry ring '{name}' appeared")
            if deadline is not None and time.monotonic() > deadline:
                raise RecorderError(f"no telemetry ring '{name}' with a live producer "
                                    f"after {self.attach_timeout_s} s")
            time.sleep(0.02)

    def run(self, on_attached: Callable[[str], None] | None = None) -> RecorderSummary:
        # the row before the first tick: a crash from here on leaves a row to repair
        self.registration.start()
        reader = self.attach()
        if on_attached is not None:
            on_attached(reader.name)
        writer = TrialWriter(self.trial_dir / RECORD_FILE, self.config.recording.flush_interval_s,
                             device=self.config.device)
        # normalised through the one typed contract, so every record names the same fields
        try:
            ring_metadata = reader.metadata
        except RingError as exc:  # the ticks are still worth recording; the record says why it has none
            log.warning("%s; recording without the ring's metadata", exc)
            ring_metadata = {}
        self.info.ring = RunMetadata.from_dict(ring_metadata).to_dict()
        if self.code:
            self.info = blind_info(self.info, self.code)
            self.registration.info = self.info
        writer.add_metadata("trial", {"trial_id": self.info.trial_id, "subject": self.info.subject,
                                      "device": self.info.device, "terrain": self.info.terrain,
                                      "config_hash": self.info.config_hash})
        writer.add_metadata("ring", {"json": json.dumps(self.info.ring)})
        writer.add_metadata("config", {"json": json.dumps(self.info.config)})
        write_trial_info(self.trial_dir, self.info)
        write_error: OSError | None = None
        try:
            try:
                reason = self._record(reader, writer)
            finally:
                self._drain(reader, writer)
                writer.finish()
        except OSError as exc:  # disk full, a file size limit, the disk gone
            write_error = exc
        finally:
            reader.close()
        if write_error is not None:
            self._write_failed(writer, write_error)
        self.info.stop_utc = utc_now()
        self.info.stop_reason = reason
        self.info.ticks_recorded = writer.ticks_written
        write_trial_info(self.trial_dir, self.info)
        self.registration.complete(self.ticks.outcome(self.info.events, stop_reason=reason))
        loss = self.info.loss
        if loss.ticks_lost or loss.events_lost:
            log.warning("recorder lost %d ticks %s and %d events", loss.ticks_lost,
                        loss.tick_ranges[:10], loss.events_lost)
        db = self.registration.db
        return RecorderSummary(str(self.trial_dir), writer.ticks_written, writer.events_written,
                               loss.ticks_lost, loss.events_lost, reason,
                               database=db.url if db is not None else "",
                               database_error=self.registration.error)

    def _write_failed(self, writer: TrialWriter, exc: OSError) -> None:
        """The record cannot be written: say so in trial.json (if it still can be written)
        and raise :class:`RecorderError` naming the file, the cause and how many ticks are
        on disk, instead of a traceback. The cut record keeps every complete chunk."""
        writer.abandon()
        on_disk = 0
        with contextlib.suppress(Exception):  # read back: exactly what a reader will find
            on_disk = int(read_record(writer.path).ticks.shape[0])
        cause = f"[Errno {exc.errno}] {exc.strerror}" if exc.errno else str(exc)
        self.info.stop_utc = utc_now()
        self.info.stop_reason = (f"record write failed after {on_disk} ticks on disk: {cause} "
                                 "(disk full or a file size limit)")
        self.info.ticks_recorded = on_disk
        with contextlib.suppress(OSError):
            write_trial_info(self.trial_dir, self.info)
        raise RecorderError(f"cannot write {writer.path}: {cause}; {on_disk} ticks are on disk; once there is "
                            f"space, `prosthesis trials repair {self.trial_dir}` makes the record whole")

    def _record(self, reader: TelemetryReader, writer: TrialWriter) -> str:
        stop_since: float | None = None
        last_alive_check = time.monotonic()
        while True:
            got = self._drain(reader, writer)
            if writer.maybe_flush() and self._events_dirty:
                write_trial_info(self.trial_dir, self.info)
                self._events_dirty = False
            if got:
                continue
            if reader.ticks.producer_closed:
                return "producer closed"
            now = time.monotonic()
            if now - last_alive_check > 0.5:
                last_alive_check = now
                if not pid_alive(reader.ticks.producer_pid):
                    return "producer died"
            if self._stop.is_set():
                stop_since = now if stop_since is None else stop_since
                if now - stop_since >= self.stop_grace_s:
                    return "stopped by signal"
            time.sleep(self.poll_s)

    def _drain(self, reader: TelemetryReader, writer: TrialWriter) -> int:
        """Read and write everything available now; returns the number of ticks."""
        total = 0
        while True:
            result = reader.ticks.read(self._next_tick, max_records=512)
            self._next_tick = result.next_seq
            if result.lost:
                self.info.loss.add_ticks(result.lost)
            writer.write_ticks(result.records)
            self.ticks.add(result.records)
            total += len(result.records)
            # flush inside a long catch-up too: the crash horizon holds while behind
            if writer.maybe_flush() and self._events_dirty:
                write_trial_info(self.trial_dir, self.info)
                self._events_dirty = False
            if len(result.records) == 0 and not result.lost:
                break
        events = reader.events.read(self._next_event)
        self._next_event = events.next_seq
        self.info.loss.events_lost += len(events.lost)
        for rec in events.records:
            event = decode_event(rec)
            if self._secret:
                event = blind_event(event, self._secret, self.code)
            writer.write_event(event)
            self.info.events.append(event)
            detail = str(event.get("detail", ""))
            if event.get("kind") == "trial_meta" and detail.startswith("subject="):
                # the subject picked on the dashboard: trial.json and the database follow it
                self.info.subject = detail.split("=", 1)[1] or self.info.subject
                self.registration.set_subject(self.info.subject)
            self._events_dirty = True
        return total


def config_hash_blinded(info: TrialInfo) -> str:
    """A blinded trial's hash is of the blinded config: the real one would give the
    controller away to anyone hashing the few candidates."""
    canonical = json.dumps(info.config, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def _emit(key: str, value: str) -> None:
    # The recorder's stdout protocol (read by `prosthesis run`), not logging.
    sys.stdout.write(f"{key}={value}\n")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m framework.trial.recorder",
                                     description="Record a running trial to MCAP.")
    parser.add_argument("config", type=Path)
    parser.add_argument("--dir", type=Path, default=None, help="parent of the trial directory")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE")
    parser.add_argument("--attach-timeout", type=float, default=None,
                        help="give up if no ring appears within this many seconds")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="recorder %(levelname)s %(message)s")
    config = load_config(args.config, args.overrides, check_plugins=False)
    parent = args.dir if args.dir is not None else Path(config.recording.dir)
    recorder = Recorder(config, parent, attach_timeout_s=args.attach_timeout)

    def on_signal(signum: int, frame: FrameType | None) -> None:
        recorder.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    _emit("trial_dir", str(recorder.trial_dir))
    try:
        summary = recorder.run(on_attached=lambda name: _emit("attached", name))
    except RecorderError as exc:
        log.error("%s", exc)
        return 2
    _emit("summary", json.dumps(asdict(summary)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
