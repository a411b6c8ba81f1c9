"""Writing and reading one trial's MCAP file.

Writing: chunked (zstd) with a chunk closed and handed to the OS at least every
``flush_interval_s``; the chunk size limit is set so high that a chunk only
ever ends at a flush, so a chunk always holds whole ticks (all channels). A
``kill -9`` then loses at most the chunk in progress: the data of a finished
``write()`` is in the page cache and survives the process.

Reading (:func:`read_record`) walks the records sequentially with
``mcap.stream_reader.StreamReader`` (CRC-checked), so a file that lost its
summary and footer in a crash still reads up to its last complete chunk. A
finished file's summary (CRC-checked) indexes every chunk: where the walk loses
its place (a damaged length field: every later record would be misread), the
chunks after it are read at their indexed offsets. A chunk that cannot be read
is refused, and located (byte offset, time range) in :attr:`RecordData.damaged`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import logging
import math
import os
import struct
import time
import zlib
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, cast

import msgspec
import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    Footer,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
)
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


_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_RECORD = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, summary_crc
_CHUNK_HEAD = 1 + 8  # a record's opcode and length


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


@dataclass(frozen=True)
class DamagedChunk:
    """A chunk the reader refused: where it is in the file and which span of the trial it held."""

    offset: int  # byte offset of the chunk record in the file
    length: int  # its bytes (the chunk index's; as far as read without one)
    start_ns: int  # log time of its first and last message (-1: its header is unreadable too)
    end_ns: int
    t_start_s: float  # the same on the loop's clock (NaN: unknown)
    t_end_s: float
    why: str

    def describe(self) -> str:
        span = (f"t {self.t_start_s:.3f}-{self.t_end_s:.3f} s" if math.isfinite(self.t_start_s)
                else f"log time {self.start_ns}-{self.end_ns} ns" if self.start_ns >= 0 else "time unknown")
        return f"byte {self.offset} ({self.length} bytes, {span})"


@dataclass
class _Summary:
    """What a finished file's summary section indexes (its CRC checked)."""

    chunks: list[ChunkIndex]  # in file order
    metadata: list[MetadataIndex]
    records: list[Schema | Channel]


def _read_summary(f: IO[bytes], size: int) -> _Summary | None:
    """The summary of a finished file, or None (a cut file, no summary, or a summary whose
    CRC or contents do not hold: the walk alone then reads the file, as before)."""
    footer_at = size - _FOOTER_RECORD - len(_MAGIC)
    if footer_at <= len(_MAGIC):
        return None
    f.seek(footer_at)
    tail = f.read(_FOOTER_RECORD + len(_MAGIC))
    if (len(tail) != _FOOTER_RECORD + len(_MAGIC) or tail[-len(_MAGIC):] != _MAGIC or tail[0] != Opcode.FOOTER
            or struct.unpack_from("<Q", tail, 1)[0] != _FOOTER_RECORD - 9):
        return None
    summary_start, _offsets, crc = struct.unpack_from("<QQI", tail, 9)
    if not len(_MAGIC) < summary_start < footer_at:
        return None
    f.seek(summary_start)
    body = f.read(footer_at - summary_start)
    # the CRC covers the summary and the footer up to its own field (the MCAP spec)
    if crc != 0 and zlib.crc32(tail[:_FOOTER_RECORD - 4], zlib.crc32(body)) != crc:
        return None
    found = _Summary([], [], [])
    try:
        for record in StreamReader(io.BytesIO(body + tail), skip_magic=True,
                                   record_size_limit=len(body) + len(tail)).records:
            if isinstance(record, ChunkIndex):
                found.chunks.append(record)
            elif isinstance(record, MetadataIndex):
                found.metadata.append(record)
            elif isinstance(record, Schema | Channel):
                found.records.append(record)
    except Exception:  # a summary that does not parse is no index
        return None
    found.chunks.sort(key=lambda c: c.chunk_start_offset)
    for index in (*((c.chunk_start_offset, c.chunk_length) for c in found.chunks),
                  *((m.offset, m.length) for m in found.metadata)):
        if not (len(_MAGIC) <= index[0] and index[1] > _CHUNK_HEAD and index[0] + index[1] <= summary_start):
            return None
    return found


def _read_at(f: IO[bytes], offset: int, length: int, opcode: int) -> Any:
    """The record of ``opcode`` at ``offset`` spanning exactly ``length`` bytes (an index's
    entry); ValueError naming what does not match."""
    f.seek(offset)
    raw = f.read(length)
    if len(raw) != length or raw[0] != opcode:
        raise ValueError(f"no {Opcode(opcode).name} record at byte {offset}")
    stream = ReadDataStream(io.BytesIO(raw[_CHUNK_HEAD:]))
    record = Chunk.read(stream) if opcode == Opcode.CHUNK else Metadata.read(stream)
    # the record's own lengths must end where the index says (its length field may be the
    # damaged one: the fields after it are what counts)
    if stream.count != length - _CHUNK_HEAD:
        raise ValueError(f"its fields span {stream.count + _CHUNK_HEAD} bytes, the index says {length}")
    return record


class _Bounded:
    """The file as the walk reads it: no read beyond the file's end (a damaged length can ask
    for exabytes, which ``BufferedReader.read`` tries to allocate) and the position counted
    (the offset of each record)."""

    def __init__(self, f: IO[bytes], size: int) -> None:
        self._f = f
        self._size = size
        self.pos = 0

    def read(self, n: int = -1) -> bytes:
        left = self._size - self.pos
        data = self._f.read(left if n < 0 else min(n, left))
        self.pos += len(data)
        return data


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
    #: the chunks refused (their ticks are missing), with where they are in the file
    damaged: list[DamagedChunk] = field(default_factory=list)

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
    damaged: list[DamagedChunk] = []  # chunks whose bytes are damaged (their CRC, lengths or compression)
    # messages read before their channel: the first chunk (which holds every schema and channel)
    # was damaged; the summary section repeats the channels, so they are resolved at the end
    orphans: list[tuple[Any, Any]] = []
    epoch: list[int] = []  # log time - loop time of a tick (to place a refused chunk on the loop's clock)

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
                if not epoch:
                    epoch.append(record.log_time - round(float(body[TIME_KEY]) * 1e9))

    def take_chunk(chunk: Chunk, offset: int, length: int) -> None:
        try:
            decoded = [(r, msgspec.json.decode(r.data) if isinstance(r, Message) else None)
                       for r in breakup_chunk(chunk, validate_crc=True)]
        except Exception as exc:  # any decoding error of damaged bytes (zstd, CRC, JSON)
            refuse(offset, length, chunk.message_start_time, chunk.message_end_time, f"{type(exc).__name__}: {exc}")
            return
        for r, body in decoded:
            take(r, body)

    def refuse(offset: int, length: int, start_ns: int, end_ns: int, why: str) -> None:
        damaged.append(DamagedChunk(offset, length, start_ns, end_ns, math.nan, math.nan, why[:120]))

    with path.open("rb") as stream:
        size = os.fstat(stream.fileno()).st_size
        summary = _read_summary(stream, size)
        indexed = {c.chunk_start_offset: c for c in summary.chunks} if summary is not None else {}
        read_chunks: set[int] = set()
        stream.seek(0)
        bounded = _Bounded(stream, size)
        # chunks are opened here, one by one: a damaged chunk (a flipped bit on the disk) costs
        # its own ticks only, and every chunk after it is still read
        reader = StreamReader(cast(IO[bytes], bounded), emit_chunks=True, validate_crcs=True,
                              record_size_limit=size)
        begin = len(_MAGIC)  # where the record being read starts
        lost = -1  # with a chunk index: where the walk lost its place (the index reads on)
        try:
            for record in reader.records:
                offset, begin = begin, bounded.pos
                if isinstance(record, Footer):
                    complete = True
                elif isinstance(record, Chunk):
                    entry = indexed.get(offset)
                    if summary is not None and (entry is None or begin != offset + entry.chunk_length):
                        # a damaged length field: what the walk reads from here on is misread
                        lost = offset
                        error = f"the record's structure is damaged at byte {offset}: chunks read by their index"
                        break
                    read_chunks.add(offset)
                    take_chunk(record, offset, begin - offset)
                elif summary is None or not isinstance(record, Metadata):  # with an index: by the index
                    take(record)
        except CRCValidationError:  # at the end of the data section: every chunk was walked
            complete = False
            error = "CRCValidationError: the data section's bytes are damaged (its CRC does not match)"
        except (EndOfFile, struct.error) as exc:
            complete = False  # also cut inside the magic after the footer: the file is not whole
            if summary is not None:
                lost = begin
                error = f"{type(exc).__name__}: the record is damaged at byte {begin}: chunks read by their index"
            else:
                # A crash cut the file: keep what the complete chunks hold.
                error = f"{type(exc).__name__}: record ends early (the recorder was killed?)"
        except McapError as exc:
            complete = False
            if not channels and summary is None:
                raise RecordError(f"{path} is not a readable MCAP file: {exc}") from exc
            lost = begin
            error = f"{type(exc).__name__} at byte {begin}: {exc}"[:300]
        except Exception as exc:  # damaged bytes outside a chunk (a metadata record, the summary)
            complete = False
            if not channels and summary is None:
                raise RecordError(f"{path} is not a readable MCAP file: {type(exc).__name__}: {exc}") from exc
            lost = begin
            error = f"{type(exc).__name__}: the record is damaged after byte {begin}: {exc}"[:300]
        if summary is not None:
            # every indexed chunk the walk did not read (after the place it lost, or skipped
            # by a damaged length), at its own offset; and the metadata by their index
            for entry in summary.chunks:
                if entry.chunk_start_offset in read_chunks:
                    continue
                try:
                    chunk = _read_at(stream, entry.chunk_start_offset, entry.chunk_length, Opcode.CHUNK)
                    if len(chunk.data) != entry.compressed_size:
                        raise ValueError(f"{len(chunk.data)} compressed bytes, the index says {entry.compressed_size}")
                except Exception as exc:
                    refuse(entry.chunk_start_offset, entry.chunk_length, entry.message_start_time,
                           entry.message_end_time, f"{type(exc).__name__}: {exc}")
                    continue
                take_chunk(chunk, entry.chunk_start_offset, entry.chunk_length)
            for index in summary.metadata:
                with contextlib.suppress(Exception):  # a damaged metadata record: its name is missing
                    take(_read_at(stream, index.offset, index.length, Opcode.METADATA))
            for record in summary.records:
                take(record)
        elif lost >= 0 and channels:
            error = f"{error}; no chunk index (the file was not finished) to find the chunks after it"[:300]
    pending, orphans = orphans, []
    for record, body in pending:
        take(record, body)
    if orphans:
        error = (f"{len(orphans)} message(s) of unknown channels dropped" + (f"; {error}" if error else ""))[:300]
    if damaged:
        anchor = epoch[0] if epoch else None
        damaged = [dataclasses.replace(d, t_start_s=(d.start_ns - anchor) / 1e9, t_end_s=(d.end_ns - anchor) / 1e9)
                   if anchor is not None and d.start_ns >= 0 else d for d in damaged]
        where = ", ".join(d.describe() for d in damaged[:3]) + (", ..." if len(damaged) > 3 else "")
        error = f"{len(damaged)} damaged chunk(s) skipped: at {where}" + (f"; {error}" if error else "")
    if damaged or lost >= 0:
        complete = False  # what a reader finds is not what was written: repair rewrites it
    ticks, incomplete = _assemble(messages)
    schema_json: dict[str, dict[str, Any]] = {}
    for channel in channels.values():
        if channel.schema_id in schemas:
            with contextlib.suppress(ValueError):  # a damaged schema: its topic has none
                schema_json[channel.topic] = json.loads(schemas[channel.schema_id].data)
    return RecordData(ticks=ticks, events=events, metadata=metadata, complete=complete,
                      duplicates=dict(duplicates), incomplete_ticks=incomplete,
                      schemas=schema_json, error=error, damaged=damaged)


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
