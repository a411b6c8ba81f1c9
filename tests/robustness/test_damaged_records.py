"""Trial records cut or damaged on disk, read back and replayed (red team, session 22).

Held before: a record cut at any byte reads back as the ticks of its complete chunks.
Found: one flipped byte in a chunk's compressed data made ``read_record`` raise zstandard's
``ZstdError`` (155 of 300 seeded flips), and one in the summary section's copy of a schema a
``UnicodeDecodeError`` (it replaced the good copy read first): the whole record unreadable,
report, repair and replay with it. Now a damaged chunk costs its own ticks only (every other
chunk is read), a damaged summary costs nothing, and anything else is a ``RecordError``.

Real parts: records written by the recorder's TrialWriter (and one by ``prosthesis run
--record``), the mcap library reading them, the replay through the real controllers.
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
from mcap.records import ChunkIndex
from mcap.stream_reader import StreamReader

from framework.trial.mcap_io import RecordData, RecordError, TrialWriter, read_record
from framework.trial.repair import repair_trial
from framework.trial.replay import replay_trial
from tests.trials.conftest import record_trial
from tests.trials.synthetic import synthetic_ticks
from tests.trials.test_schemas import assert_ticks_equal

CHUNK = 50
N_TICKS = 300


@pytest.fixture(scope="module")
def record(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, np.ndarray]:
    """A finished record of six chunks of 50 synthetic ticks, and the ticks."""
    path = tmp_path_factory.mktemp("rec") / "record.mcap"
    ticks = synthetic_ticks(N_TICKS)
    writer = TrialWriter(path, flush_interval_s=1e9)
    writer.add_metadata("ring", {"json": "{}"})
    for start in range(0, N_TICKS, CHUNK):
        writer.write_ticks(ticks[start:start + CHUNK])
        writer.flush()  # one chunk per block
    writer.finish()
    return path.read_bytes(), ticks


def chunk_spans(raw_path: Path) -> list[tuple[int, int]]:
    """(start, length) of each chunk record, from the file's own chunk index."""
    with raw_path.open("rb") as stream:
        return [(r.chunk_start_offset, r.chunk_length)
                for r in StreamReader(stream, emit_chunks=True).records if isinstance(r, ChunkIndex)]


def read_or_refuse(path: Path) -> RecordData | None:
    try:
        return read_record(path)
    except RecordError:
        return None


def test_a_cut_at_any_byte_reads_back_as_a_prefix(record: tuple[bytes, np.ndarray], tmp_path: Path) -> None:
    raw, _ = record
    path = tmp_path / "cut.mcap"
    for cut in range(0, len(raw), max(1, len(raw) // 150)):
        path.write_bytes(raw[:cut])
        data = read_or_refuse(path)
        if data is not None:
            n = len(data.ticks)
            assert n % CHUNK == 0 and data.ticks["seq"].tolist() == list(range(n)), cut
            assert not data.complete or cut == len(raw)


def test_seeded_byte_flips_are_data_or_a_record_error(record: tuple[bytes, np.ndarray], tmp_path: Path) -> None:
    raw, _ = record
    path = tmp_path / "flip.mcap"
    rng = random.Random(22)
    outcomes = {"read": 0, "refused": 0}
    for _ in range(200):
        damaged = bytearray(raw)
        damaged[rng.randrange(len(raw))] ^= 1 << rng.randrange(8)
        path.write_bytes(bytes(damaged))
        data = read_or_refuse(path)  # before: ZstdError, UnicodeDecodeError out of read_record
        if data is None:
            outcomes["refused"] += 1
            continue
        outcomes["read"] += 1
        seqs = data.ticks["seq"].tolist()
        assert len(seqs) % CHUNK == 0 and seqs == sorted(set(seqs))  # whole chunks, in order
        assert len(seqs) >= N_TICKS - CHUNK or data.error  # at most one chunk lost, or it says why
    assert outcomes["read"] >= 150  # a flip in the header's schemas is refused (no channel read yet)


@pytest.mark.parametrize("damaged_chunk", [0, 1], ids=["first-chunk", "second-chunk"])
def test_a_damaged_chunk_costs_its_own_ticks_only(record: tuple[bytes, np.ndarray], tmp_path: Path,
                                                  damaged_chunk: int) -> None:
    # the first chunk holds every schema and channel: its damage must not take the rest with it
    # (the summary repeats them; review22b found the record unreadable)
    raw, ticks = record
    trial = tmp_path / "trial"
    trial.mkdir()
    path = trial / "record.mcap"
    path.write_bytes(raw)
    spans = chunk_spans(path)
    assert len(spans) == N_TICKS // CHUNK
    start, length = spans[damaged_chunk]
    damaged = bytearray(raw)
    damaged[start + length // 2] ^= 0x40  # inside that chunk's compressed data
    path.write_bytes(bytes(damaged))
    data = read_record(path)
    assert not data.complete and data.error.startswith("1 damaged chunk(s) skipped")
    kept = np.r_[0:damaged_chunk * CHUNK, (damaged_chunk + 1) * CHUNK:N_TICKS]
    assert_ticks_equal(data.ticks, ticks[kept])  # every other tick, exactly
    result = repair_trial(trial)
    assert result.repaired and result.ticks == N_TICKS - CHUNK and read_record(path).complete


@pytest.fixture(scope="module")
def recorded_trial(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_trial(tmp_path_factory.mktemp("run"), "dr", "duration_s: 1.0\nrecording: {flush_interval_s: 0.1}\n",
                        120)


def test_replay_of_a_damaged_record_replays_what_it_holds_and_says_so(recorded_trial: Path) -> None:
    path = recorded_trial / "record.mcap"
    whole = read_record(path)
    spans = chunk_spans(path)
    assert len(spans) >= 3
    start, length = spans[1]
    damaged = bytearray(path.read_bytes())
    damaged[start + length // 2] ^= 0x40
    path.write_bytes(bytes(damaged))
    result = replay_trial(recorded_trial, "joint_pd")  # before: ZstdError
    assert 0 < result.ticks < len(whole.ticks) and result.gaps == 1
    assert any("damaged chunk(s) skipped" in note for note in result.notes)
    assert any("gaps" in note for note in result.notes)
