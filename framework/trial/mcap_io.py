"""Writing and reading one trial's MCAP file.

Writing: chunked (zstd) with a chunk closed and handed to the OS at least every
``flush_interval_s``; the chunk size limit is set so high that a chunk only
ever ends at a flush, so a chunk always holds whole ticks (all channels). A
``kill -9`` then loses at most the chunk in progress: the data of a finished
``write()`` is in the page cache and survives the process.

Reading (:func:`read_record`) walks the records sequentially with
``mcap.stream_reader.StreamReader`` (CRC-checked), so a file that lost its
summary and footer in a crash still reads up to its last complete chunk.
"""

from __future__ import annotations

import contextlib
import json
import logging
import struct
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import msgspec
import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from framework.config.device import DeviceSpec
from framework.telemetry.record import TICK_DTYPE, empty_tick
from framework.trial.schemas import (
    EVENT_SCHEMA,
    EVENT_TOPIC,
    SEQ_KEY,
    TICK_CHANNELS,
    TIME_KEY,
    ChannelSpec,
    channel_by_topic,
    channel_has_data,
    encode_block,
    json_schema,
)

if TYPE_CHECKING:
    from framework.trial.foxglove import FoxgloveScene

log = logging.getLogger(__name__)

PROFILE = "prosthesis-trial"
#: Far above any flush interval's worth of ticks: chunks end only at flushes.
_CHUNK_LIMIT_BYTES = 1 << 30


class RecordError(Exception):
    """A trial record is missing, unreadable or not a trial record."""


class TrialWriter:
    """Writes tick blocks and events of one trial to an MCAP file."""

    def __init__(self, path: Path, flush_interval_s: float = 0.5,
                 device: DeviceSpec | None = None, foxglove_hz: float = 50.0) -> None:
        """``device``: also write the Foxglove 3D topics (``framework.trial.foxglove``)."""
        self.path = path
        self.flush_interval_s = flush_interval_s
        self._file: IO[bytes] = open(path, "wb")  # noqa: SIM115 - closed in finish()
        self._writer = Writer(self._file, chunk_size=_CHUNK_LIMIT_BYTES,
                              compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="prosthesis-control trial recorder")
        self._channels: dict[str, int] = {}
        for spec in TICK_CHANNELS:
            self._channels[spec.topic] = self._register(spec.topic, json_schema(spec))
        self._channels[EVENT_TOPIC] = self._register(EVENT_TOPIC, EVENT_SCHEMA)
        self._scene: FoxgloveScene | None = None
        if device is not None:
            from framework.trial import foxglove

            self._scene = foxglove.FoxgloveScene(device, foxglove_hz)
            for topic, schema in ((foxglove.TF_TOPIC, foxglove.FRAME_TRANSFORMS_SCHEMA),
                                  (foxglove.GRF_TOPIC, foxglove.SCENE_UPDATE_SCHEMA),
                                  (foxglove.DESCRIPTION_TOPIC, foxglove.STRING_SCHEMA)):
                self._channels[topic] = self._register(topic, schema)
            self._description_written = False
        self._epoch_ns: int | None = None
        self._last_flush = time.monotonic()
        self.ticks_written = 0
        self.events_written = 0
        self._finished = False

    def _register(self, topic: str, schema: dict[str, Any]) -> int:
        schema_id = self._writer.register_schema(
            name=str(schema["title"]), encoding="jsonschema", data=json.dumps(schema).encode())
        return self._writer.register_channel(topic=topic, message_encoding="json",
                                             schema_id=schema_id)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def _log_time(self, t_s: float, wall_ns: int) -> int:
        # Log time = first tick's wall clock + loop clock: real time on hardware, and
        # simulated time (anchored at the start) when the simulation runs faster.
        if self._epoch_ns is None:
            self._epoch_ns = int(wall_ns) - round(t_s * 1e9)
        return max(0, self._epoch_ns + round(t_s * 1e9))

    def write_ticks(self, block: np.ndarray) -> None:
        if len(block) == 0:
            return
        times = [self._log_time(float(t), int(w)) for t, w in zip(block["t_s"], block["wall_ns"],
                                                                 strict=True)]
        seqs = [int(s) & 0xFFFF_FFFF for s in block["seq"]]
        encoded = [(self._channels[spec.topic], encode_block(block, spec))
                   for spec in TICK_CHANNELS if channel_has_data(block, spec)]
        # Tick-major order, so the messages of one tick sit together in the file.
        for i, log_time in enumerate(times):
            for channel_id, messages in encoded:
                self._writer.add_message(channel_id, log_time=log_time, data=messages[i],
                                         publish_time=log_time, sequence=seqs[i])
        if self._scene is not None:
            self._write_scene(block, times)
        self.ticks_written += len(block)

    def _write_scene(self, block: np.ndarray, times: list[int]) -> None:
        from framework.trial import foxglove

        scene = self._scene
        assert scene is not None
        if not self._description_written:
            self._description_written = True
            t0 = times[0]
            self._writer.add_message(self._channels[foxglove.DESCRIPTION_TOPIC], log_time=t0,
                                     data=scene.description_message(), publish_time=t0)
            self._writer.add_attachment(create_time=t0, log_time=t0,
                                        name=foxglove.URDF_ATTACHMENT, media_type="application/xml",
                                        data=scene.urdf.encode())
        for i in scene.pick(block["t_s"]):
            tick, log_time = block[i], times[i]
            self._writer.add_message(self._channels[foxglove.TF_TOPIC], log_time=log_time,
                                     data=json.dumps(scene.transforms(tick, log_time)).encode(),
                                     publish_time=log_time)
            self._writer.add_message(self._channels[foxglove.GRF_TOPIC], log_time=log_time,
                                     data=json.dumps(scene.grf(tick, log_time)).encode(),
                                     publish_time=log_time)

    def write_event(self, event: dict[str, Any]) -> None:
        log_time = self._log_time(float(event["t"]), int(event["wall_ns"]))
        self._writer.add_message(self._channels[EVENT_TOPIC], log_time=log_time,
                                 data=json.dumps(event).encode(), publish_time=log_time,
                                 sequence=int(event["seq"]) & 0xFFFF_FFFF)
        self.events_written += 1

    def maybe_flush(self) -> bool:
        """Flush when the flush interval has passed; True if it flushed."""
        if time.monotonic() - self._last_flush < self.flush_interval_s:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        self._writer.flush()
        self._last_flush = time.monotonic()

    def abandon(self) -> None:
        """Close the file as it is, after a write failed (no footer: a cut record, which
        ``repair_record`` makes whole). Never raises."""
        self._finished = True
        with contextlib.suppress(OSError, ValueError):
            self._file.close()

    def finish(self) -> None:
        """Write the summary and footer (a complete, indexed file) and close."""
        if self._finished:
            return
        self._finished = True
        self._writer.finish()
        self._file.close()


@dataclass
class RecordData:
    """A trial record read back: ticks as a ``TICK_DTYPE`` array, events, metadata."""

    ticks: np.ndarray
    events: list[dict[str, Any]]
    metadata: dict[str, dict[str, str]]
    #: the file ends with a footer (the recorder finished it)
    complete: bool
    #: per topic, tick sequence numbers seen more than once
    duplicates: dict[str, int] = field(default_factory=dict)
    #: ticks dropped because a channel of theirs was missing (truncated tail)
    incomplete_ticks: int = 0
    schemas: dict[str, dict[str, Any]] = field(default_factory=dict)
    error: str = ""

    def ring_metadata(self) -> dict[str, Any]:
        raw = self.metadata.get("ring", {}).get("json", "{}")
        result: dict[str, Any] = json.loads(raw)
        return result


def _assemble(messages: dict[str, dict[int, dict[str, Any]]]) -> tuple[np.ndarray, int]:
    specs = channel_by_topic()
    required = [s for s in TICK_CHANNELS if not s.optional]
    seq_sets = [set(messages.get(s.topic, {})) for s in required]
    common = set.intersection(*seq_sets) if seq_sets else set()
    every = set.union(*seq_sets) if seq_sets else set()
    seqs = sorted(common)
    ticks = np.zeros(len(seqs), dtype=TICK_DTYPE)
    ticks[:] = empty_tick()
    if not seqs:
        return ticks, len(every)
    ticks[SEQ_KEY] = seqs
    first = messages[required[0].topic]
    ticks[TIME_KEY] = [first[s][TIME_KEY] for s in seqs]
    for topic, by_seq in messages.items():
        spec: ChannelSpec = specs[topic]
        rows = [by_seq.get(s) for s in seqs]
        present = np.array([r is not None for r in rows])
        for name in spec.fields:
            dtype = TICK_DTYPE.fields[name][0] if TICK_DTYPE.fields else None
            assert dtype is not None
            values = [r[name] for r in rows if r is not None]
            column = np.array(values, dtype=dtype.base)
            if present.all():
                ticks[name] = column
            else:
                ticks[name][present] = column
    return ticks, len(every) - len(seqs)


def read_record(path: Path) -> RecordData:
    """Read a trial MCAP file, finished or cut short by a crash.

    Raises :class:`RecordError` if the file is missing or is not MCAP at all.
    """
    if not path.is_file():
        raise RecordError(f"no trial record at {path}")
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: dict[str, dict[int, dict[str, Any]]] = defaultdict(dict)
    duplicates: dict[str, int] = defaultdict(int)
    events: list[dict[str, Any]] = []
    metadata: dict[str, dict[str, str]] = {}
    complete = False
    error = ""
    specs = channel_by_topic()
    skipped = 0  # chunks whose bytes are damaged (their CRC or their compression fails)
    # messages read before their channel: the first chunk (which holds every schema and channel)
    # was damaged; the summary section repeats the channels, so they are resolved at the end
    orphans: list[tuple[Any, Any]] = []

    def take(record: Any, body: Any = None) -> None:
        # the first copy: the summary section repeats schemas and channels, and a damaged
        # repeat must not replace the good one the messages were read with
        if isinstance(record, Schema):
            schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            channels.setdefault(record.id, record)
        elif isinstance(record, Metadata):
            metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                orphans.append((record, body))
                return
            topic = channel.topic
            if body is None:
                body = msgspec.json.decode(record.data)
            if topic == EVENT_TOPIC:
                events.append(body)
            elif topic in specs:
                seq = int(body[SEQ_KEY])
                if seq in messages[topic]:
                    duplicates[topic] += 1
                messages[topic][seq] = body

    with path.open("rb") as stream:
        # chunks are opened here, one by one: a damaged chunk (a flipped bit on the disk) costs
        # its own ticks only, and every chunk after it is still read
        reader = StreamReader(stream, emit_chunks=True, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, Footer):
                    complete = True
                elif isinstance(record, Chunk):
                    try:
                        decoded = [(r, msgspec.json.decode(r.data) if isinstance(r, Message) else None)
                                   for r in breakup_chunk(record, validate_crc=True)]
                    except Exception:  # any decoding error of damaged bytes (zstd, CRC, JSON)
                        skipped += 1
                        continue
                    for r, body in decoded:
                        take(r, body)
                else:
                    take(record)
        except (EndOfFile, CRCValidationError, struct.error) as exc:
            # A crash cut the file: keep what the complete chunks hold.
            error = f"{type(exc).__name__}: record ends early (the recorder was killed?)"
        except McapError as exc:
            if not channels:
                raise RecordError(f"{path} is not a readable MCAP file: {exc}") from exc
            error = f"{type(exc).__name__}: {exc}"
        except Exception as exc:  # damaged bytes outside a chunk (a metadata record, the summary)
            if not channels:
                raise RecordError(f"{path} is not a readable MCAP file: {type(exc).__name__}: {exc}") from exc
            error = f"{type(exc).__name__}: the record is damaged after this point: {exc}"[:300]
    pending, orphans = orphans, []
    for record, body in pending:
        take(record, body)
    if orphans:
        error = (f"{len(orphans)} message(s) of unknown channels dropped" + (f"; {error}" if error else ""))[:300]
    if skipped:
        complete = False  # what a reader finds is not what was written: repair rewrites it
        error = f"{skipped} damaged chunk(s) skipped" + (f"; {error}" if error else "")
    ticks, incomplete = _assemble(messages)
    schema_json: dict[str, dict[str, Any]] = {}
    for channel in channels.values():
        if channel.schema_id in schemas:
            with contextlib.suppress(ValueError):  # a damaged schema: its topic has none
                schema_json[channel.topic] = json.loads(schemas[channel.schema_id].data)
    return RecordData(ticks=ticks, events=events, metadata=metadata, complete=complete,
                      duplicates=dict(duplicates), incomplete_ticks=incomplete,
                      schemas=schema_json, error=error)


def repair_record(source: Path, target: Path) -> RecordData:
    """Rewrite a crash-truncated record as a complete, indexed MCAP file."""
    data = read_record(source)
    writer = TrialWriter(target, flush_interval_s=1e9)
    for name, values in data.metadata.items():
        writer.add_metadata(name, values)
    writer.write_ticks(data.ticks)
    for event in data.events:
        writer.write_event(event)
    writer.finish()
    return data
