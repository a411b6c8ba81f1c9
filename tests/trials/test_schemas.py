"""MCAP channel table, JSON encoding and the record file format."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema  # type: ignore[import-untyped]  # via schemathesis (dev extra)
import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader

from framework.telemetry import TICK_DTYPE
from framework.trial.mcap_io import TrialWriter, read_record, repair_record
from framework.trial.schemas import TICK_CHANNELS, encode_block, json_schema
from tests.trials.synthetic import synthetic_ticks


def assert_ticks_equal(a: np.ndarray, b: np.ndarray) -> None:
    assert len(a) == len(b)
    for name in TICK_DTYPE.names or ():
        if a[name].dtype.kind == "f":
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)  # NaN == NaN here
        else:
            assert np.array_equal(a[name], b[name]), name


def test_every_tick_field_is_on_exactly_one_channel() -> None:
    fields = [f for spec in TICK_CHANNELS for f in spec.fields]
    assert len(fields) == len(set(fields))
    assert set(fields) | {"seq", "t_s"} == set(TICK_DTYPE.names or ())


def _reject_constant(token: str) -> None:
    raise AssertionError(f"non-standard JSON token {token}")


def test_messages_are_standard_json_and_match_their_schemas() -> None:
    ticks = synthetic_ticks(50)
    ticks["sensor_t_sample_s"][0, 2] = -np.inf
    ticks["clf_v"][1] = np.inf
    for spec in TICK_CHANNELS:
        schema = json_schema(spec)
        jsonschema.Draft202012Validator.check_schema(schema)
        for raw in encode_block(ticks, spec):
            message = json.loads(raw, parse_constant=_reject_constant)
            jsonschema.validate(message, schema)


def test_file_round_trip_is_bit_exact_with_nan_and_infinity(tmp_path: Path) -> None:
    ticks = synthetic_ticks(600, seed=3)
    ticks["est_ground"][:, 0] = np.nan
    ticks["sensor_t_sample_s"][:5, 1] = -np.inf
    ticks["solve_us"][7] = np.float32(1.0 / 3.0)
    writer = TrialWriter(tmp_path / "r.mcap", flush_interval_s=0.1)
    writer.add_metadata("ring", {"json": json.dumps({"rate_hz": 200.0})})
    writer.write_ticks(ticks[:300])
    writer.flush()
    writer.write_ticks(ticks[300:])
    event = {"seq": 0, "t": 1.5, "tick_seq": 300, "wall_ns": 1, "kind": "mark",
             "source": "operator:x", "detail": "NaN Infinity in text stays text"}
    writer.write_event(event)
    writer.finish()
    data = read_record(tmp_path / "r.mcap")
    assert data.complete and not data.error and data.duplicates == {}
    assert_ticks_equal(data.ticks, ticks)
    assert data.events == [event]
    assert data.ring_metadata() == {"rate_hz": 200.0}
    with (tmp_path / "r.mcap").open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    assert summary.statistics is not None
    assert summary.statistics.message_count == 600 * len(TICK_CHANNELS) + 1


def test_optional_sim_truth_channel_is_left_out_on_hardware(tmp_path: Path) -> None:
    ticks = synthetic_ticks(100, sim_truth=False)
    writer = TrialWriter(tmp_path / "hw.mcap")
    writer.write_ticks(ticks)
    writer.finish()
    with (tmp_path / "hw.mcap").open("rb") as stream:
        topics = [channel.topic for _, channel, _ in make_reader(stream).iter_messages()]
    assert "/sim_truth" not in topics
    assert topics.count("/joint_states") == 100
    assert np.isnan(read_record(tmp_path / "hw.mcap").ticks["true_q"]).all()


@pytest.mark.parametrize("cut_fraction", [0.35, 0.6, 0.999])
def test_truncated_file_reads_up_to_the_last_flushed_chunk(tmp_path: Path, cut_fraction: float) -> None:
    ticks = synthetic_ticks(1000, seed=1)
    path = tmp_path / "cut.mcap"
    writer = TrialWriter(path)
    sizes = []
    for start in range(0, 1000, 100):  # one chunk per 100 ticks
        writer.write_ticks(ticks[start:start + 100])
        writer.flush()
        sizes.append(path.stat().st_size)
    writer.finish()
    raw = path.read_bytes()
    cut = int(len(raw) * cut_fraction)
    (tmp_path / "crashed.mcap").write_bytes(raw[:cut])
    data = read_record(tmp_path / "crashed.mcap")
    whole_chunks = sum(1 for size in sizes if size <= cut)
    assert not data.complete
    assert len(data.ticks) == 100 * whole_chunks
    assert_ticks_equal(data.ticks, ticks[:100 * whole_chunks])
    # the non-seeking reader of the mcap library reads the same messages until the cut
    count = 0
    with (tmp_path / "crashed.mcap").open("rb") as stream:
        try:
            for _ in NonSeekingReader(stream).iter_messages(log_time_order=False):
                count += 1
        except Exception:  # the library raises at the cut; what it yielded before counts
            pass
    assert count == 100 * whole_chunks * len(TICK_CHANNELS)
    fixed = repair_record(tmp_path / "crashed.mcap", tmp_path / "fixed.mcap")
    assert len(fixed.ticks) == len(data.ticks)
    with (tmp_path / "fixed.mcap").open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 100 * whole_chunks * len(TICK_CHANNELS)
