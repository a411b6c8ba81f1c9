"""A damaged length field of a chunk costs that chunk at most (red team, session 23).

Found: the reader walks the file record by record, each record's length saying where the
next one starts. One flipped bit in a middle chunk's record length (or in the length of its
compressed data) sent the walk into the middle of later records: every later chunk was lost
("record ends early (the recorder was killed?)", or a ``RecordLengthLimitExceeded``), and a
length of 2**62 made the reader try to allocate it (``MemoryError``). A finished record's
summary (our recorder writes one when it closes the file; CRC-checked) indexes every chunk:
the reader now reads the chunks after the place the walk lost at their indexed offsets, and
reports each chunk it refuses with its byte offset and time range.

Real parts: a record written by ``prosthesis run --record`` (the recorder), damaged on disk,
read back by ``read_record``; the expected counts come from the undamaged file read with the
mcap library itself.
"""

from __future__ import annotations

import struct
from collections import Counter
from pathlib import Path

import msgspec
import pytest
from mcap.records import Chunk, ChunkIndex, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from framework.trial.mcap_io import read_record
from framework.trial.schemas import EVENT_TOPIC, TICK_CHANNELS
from tests.trials.conftest import record_trial
from tests.trials.test_schemas import assert_ticks_equal

#: the first required tick topic: one message per tick (a tick is whole in one chunk)
TICK_TOPIC = next(s.topic for s in TICK_CHANNELS if not s.optional)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_trial(tmp_path_factory.mktemp("run"), "cl", "duration_s: 1.0\nrecording: {flush_interval_s: 0.1}\n",
                        120) / "record.mcap"


def library_view(path: Path) -> tuple[list[ChunkIndex], list[Counter[str]]]:
    """The file's chunk index and, per chunk in file order, its messages per topic, as the
    mcap library reads them."""
    with path.open("rb") as stream:
        records = list(StreamReader(stream, emit_chunks=True, validate_crcs=True).records)
    channels = {r.id: r.topic for r in records if type(r).__name__ == "Channel"}
    per_chunk: list[Counter[str]] = []
    for chunk in (r for r in records if isinstance(r, Chunk)):
        inner = breakup_chunk(chunk, validate_crc=True)
        channels.update({r.id: r.topic for r in inner if type(r).__name__ == "Channel"})
        per_chunk.append(Counter(channels[r.channel_id] for r in inner if isinstance(r, Message)))
    index = sorted((r for r in records if isinstance(r, ChunkIndex)), key=lambda c: c.chunk_start_offset)
    return index, per_chunk


def damage(raw: bytes, entry: ChunkIndex, field: str) -> bytes:
    """``raw`` with one length field of the chunk at ``entry`` changed by one flipped bit."""
    out = bytearray(raw)
    start = entry.chunk_start_offset
    if field == "record length +1 MiB":  # the walk would read a MiB of later records as padding
        at, bit = start + 1, 20
    elif field == "record length 2**40":  # beyond the file: RecordLengthLimitExceeded
        at, bit = start + 1, 40
    else:  # "data length shorter": the chunk's compressed bytes cut, later bytes read as records
        at = start + 9 + 8 + 8 + 8 + 4 + 4 + len(entry.compression)
        value = struct.unpack_from("<Q", raw, at)[0]
        assert value == entry.compressed_size
        bit = value.bit_length() - 1  # its highest set bit: the length shrinks by half or more
    (value,) = struct.unpack_from("<Q", out, at)
    struct.pack_into("<Q", out, at, value ^ (1 << bit))
    return bytes(out)


@pytest.mark.parametrize("field", ["record length +1 MiB", "record length 2**40", "data length shorter"])
def test_a_damaged_length_in_a_middle_chunk_costs_that_chunk_at_most(
        recorded: Path, tmp_path: Path, field: str) -> None:
    index, per_chunk = library_view(recorded)
    assert len(index) == len(per_chunk) >= 5  # the recorder finished the file: its summary indexes every chunk
    whole = read_record(recorded)
    assert whole.complete and whole.error == ""
    assert len(whole.ticks) == sum(c[TICK_TOPIC] for c in per_chunk)
    assert len(whole.events) == sum(c[EVENT_TOPIC] for c in per_chunk)

    middle = len(index) // 2
    in_middle = set(_seqs(recorded, middle))
    assert len(in_middle) == per_chunk[middle][TICK_TOPIC] > 0
    path = tmp_path / "record.mcap"
    path.write_bytes(damage(recorded.read_bytes(), index[middle], field))
    data = read_record(path)  # before: every chunk after the middle one lost (or MemoryError)

    # that chunk's bytes cannot be read with its data cut: it alone is refused; with only the
    # record's length wrong its own fields (CRC-checked) are intact and it comes back too
    lost = per_chunk[middle] if field == "data length shorter" else Counter()
    # every other chunk's messages come back, exactly as written
    assert len(data.ticks) == len(whole.ticks) - lost[TICK_TOPIC]
    assert len(data.events) == len(whole.events) - lost[EVENT_TOPIC]
    keep = [int(s) not in in_middle or not lost for s in whole.ticks["seq"]]
    assert_ticks_equal(data.ticks, whole.ticks[keep])
    assert data.metadata == whole.metadata and not data.complete  # repair rewrites it
    # and the report says which chunk was refused, where
    assert whole.damaged == []
    if lost:
        assert [d.offset for d in data.damaged] == [index[middle].chunk_start_offset]
        refused = data.damaged[0]
        assert refused.length == index[middle].chunk_length
        assert (refused.start_ns, refused.end_ns) == (index[middle].message_start_time, index[middle].message_end_time)
        # on the loop's clock: log time = the first tick's (wall-anchored) epoch + loop time
        epoch = _epoch(recorded)
        assert refused.t_start_s == (index[middle].message_start_time - epoch) / 1e9
        assert refused.t_end_s == (index[middle].message_end_time - epoch) / 1e9
        ticks_t = whole.ticks["t_s"][[int(s) in in_middle for s in whole.ticks["seq"]]]
        assert refused.t_start_s <= ticks_t.min() + 1e-9 and refused.t_end_s >= ticks_t.max() - 1e-9
        assert data.error.startswith(f"1 damaged chunk(s) skipped: at byte {refused.offset} ")
        assert f"t {refused.t_start_s:.3f}-" in data.error
    else:
        assert data.damaged == []
        assert f"at byte {index[middle].chunk_start_offset}" in data.error


def _epoch(path: Path) -> int:
    """Log time minus loop time of the record's ticks (the recorder's anchor)."""
    with path.open("rb") as stream:
        records = list(StreamReader(stream, emit_chunks=True).records)
    chunks = [r for r in records if isinstance(r, Chunk)]
    channels = {r.id: r.topic for c in chunks for r in breakup_chunk(c) if type(r).__name__ == "Channel"}
    first = next(r for r in breakup_chunk(chunks[0]) if isinstance(r, Message) and channels[r.channel_id] == TICK_TOPIC)
    return int(first.log_time - round(float(msgspec.json.decode(first.data)["t_s"]) * 1e9))


def _seqs(path: Path, chunk_number: int) -> list[int]:
    """Tick sequence numbers in one chunk, as the mcap library reads them."""
    with path.open("rb") as stream:
        records = list(StreamReader(stream, emit_chunks=True).records)
    chunks = [r for r in records if isinstance(r, Chunk)]
    channels = {r.id: r.topic for c in chunks for r in breakup_chunk(c) if type(r).__name__ == "Channel"}
    return [int(msgspec.json.decode(r.data)["seq"]) for r in breakup_chunk(chunks[chunk_number])
            if isinstance(r, Message) and channels[r.channel_id] == TICK_TOPIC]


@pytest.mark.parametrize("cut", [1, 2, 7])
def test_a_record_cut_inside_its_closing_magic_is_not_complete(recorded: Path, tmp_path: Path, cut: int) -> None:
    # found with the cut test above (its byte positions depend on the record's length): the
    # footer was read, the magic after it was not, and the record read as finished
    path = tmp_path / "record.mcap"
    path.write_bytes(recorded.read_bytes()[:-cut])
    data = read_record(path)
    assert not data.complete and "record ends early" in data.error  # before: complete, so never repaired
    assert len(data.ticks) == len(read_record(recorded).ticks)  # and nothing of it is lost
