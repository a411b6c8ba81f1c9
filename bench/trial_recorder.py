"""Recorder throughput: MCAP encode+write and read-back per tick, against a
same-run baseline (publishing and reading the same ticks through the ring).
Prints one JSON object."""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from framework.telemetry import TelemetryReader, TelemetryWriter
from framework.trial.executors import _untrack_same_process_reader
from framework.trial.mcap_io import TrialWriter, read_record
from tests.trials.synthetic import synthetic_ticks

N = 5000


def main() -> None:
    ticks = synthetic_ticks(N, 500.0)
    name = f"bench{os.getpid()}"
    writer = TelemetryWriter(name, 1 << 14, {})
    reader = TelemetryReader(name)
    _untrack_same_process_reader(reader)  # same process as the writer
    start = time.perf_counter()
    for i in range(N):
        writer.ticks.publish(ticks[i])
    got = reader.ticks.read(0, max_records=N)
    ring_us = (time.perf_counter() - start) / N * 1e6
    reader.close()
    writer.close()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        start = time.perf_counter()
        record = TrialWriter(path, flush_interval_s=0.5)
        for block in range(0, N, 100):  # the recorder writes what each poll returned
            record.write_ticks(ticks[block:block + 100])
            record.maybe_flush()
        record.finish()
        write_us = (time.perf_counter() - start) / N * 1e6
        size = path.stat().st_size
        start = time.perf_counter()
        back = read_record(path)
        read_us = (time.perf_counter() - start) / N * 1e6
    print(json.dumps({
        "ticks": N, "ring_publish_read_us_per_tick": round(ring_us, 2),
        "mcap_write_us_per_tick": round(write_us, 1), "mcap_read_us_per_tick": round(read_us, 1),
        "write_vs_ring": round(write_us / ring_us, 1), "bytes_per_tick": round(size / N),
        "max_tick_rate_hz": round(1e6 / write_us), "read_back_ok": len(back.ticks) == len(got.records) == N,
    }))


if __name__ == "__main__":
    main()
