"""The telemetry rings as a shared-memory surface (red team, session 22).

Before: the producer read its sequence number back from the shared header every publish, so a
second process that wrote the header's ``write_seq`` (2**64 - 1) made every publish raise
(OverflowError) and the run end in a controlled stop 25 ticks later; a reader then computed a
loss list of ~2**64 entries; a corrupt capacity or metadata length gave a numpy TypeError or a
JSONDecodeError where a ``RingError`` was due (the dashboard never attached, the recorder died).

Real parts: the loop's own TelemetryWriter in /dev/shm, the corrupting and dying readers are
separate processes, the dashboard's TelemetrySource and the ring readers are the real ones.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from dashboard.source import LoopStatus, TelemetrySource
from framework.config import load_config
from framework.loop import ControlLoop
from framework.telemetry import TICK_DTYPE, RingError, TelemetryReader
from framework.telemetry.ring import RingReader
from tests.conftest import CONFIGS
from tests.waiting import wait_until

POKE = """
import sys
import numpy as np
from multiprocessing import resource_tracker, shared_memory
shm = shared_memory.SharedMemory(name=sys.argv[1])
resource_tracker.unregister(shm._name, "shared_memory")  # not ours to unlink
header = np.ndarray((8,), dtype="<u8", buffer=shm.buf)
for pair in sys.argv[2:]:
    where, value = pair.split("=")
    if where == "meta":
        raw = value.encode()
        shm.buf[64:64 + len(raw)] = raw
    else:
        header[int(where)] = np.uint64(int(value))
del header
shm.close()
"""


def poke(segment: str, *writes: str) -> None:
    """Another process of this user writes into the segment (header word index = value)."""
    subprocess.run([sys.executable, "-c", POKE, segment, *writes], check=True, timeout=60)


def running_loop(name: str) -> ControlLoop:
    config = load_config(CONFIGS / "bench_stand.yaml", ["scheduler.realtime=false", f"telemetry.name={name}"])
    loop = ControlLoop.from_config(config, telemetry=True)
    loop.hal.start()
    return loop


def test_a_process_writing_the_ring_header_cannot_stop_the_loop(telemetry_name: str) -> None:
    loop = running_loop(telemetry_name)
    assert loop.telemetry is not None
    try:
        for i in range(10):
            assert loop.tick(i, i * loop.dt, 0.0)
        reader = TelemetryReader(telemetry_name)
        poke(loop.telemetry.ticks.name, f"3={2**64 - 1}")
        poke(loop.telemetry.events.name, f"3={2**63}")
        # the forged head is not believed: nothing read, nothing reported lost
        result = reader.ticks.read(0)
        assert result.records.size == 0 and result.lost == [] and result.next_seq == 0
        for i in range(10, 60):  # before: OverflowError in every publish, controlled stop at tick 34
            assert loop.tick(i, i * loop.dt, 0.0), loop.stop_reason
        assert not [e for e in loop.events if e["kind"] == "stage_failed"]
        result = reader.ticks.read(0, max_records=1000)
        assert result.lost == [] and result.records["seq"].tolist() == list(range(60))
        assert reader.ticks.write_seq == 60  # the producer wrote its own count back
        reader.close()
    finally:
        loop.hal.stop()
        loop.close()


@pytest.mark.parametrize(("word", "value"), [(1, 0), (1, 10**9), (4, 10**6)])
def test_a_corrupt_header_is_a_ring_error_naming_it(word: int, value: int, telemetry_name: str) -> None:
    loop = running_loop(telemetry_name)
    assert loop.telemetry is not None
    try:
        loop.tick(0, 0.0, 0.0)
        poke(loop.telemetry.ticks.name, f"{word}={value}")
        with pytest.raises(RingError, match="corrupt header"):
            RingReader(loop.telemetry.ticks.name, TICK_DTYPE)
        assert loop.tick(1, loop.dt, 0.0)  # the producer does not care
    finally:
        loop.hal.stop()
        loop.close()


def test_corrupt_metadata_still_lets_the_dashboard_follow_the_ticks(telemetry_name: str) -> None:
    loop = running_loop(telemetry_name)
    assert loop.telemetry is not None
    try:
        poke(loop.telemetry.ticks.name, "meta={not json\xff")
        reader = TelemetryReader(telemetry_name)
        with pytest.raises(RingError, match="corrupt metadata"):
            _ = reader.metadata
        reader.close()
        source = TelemetrySource(loop.config)
        for i in range(5):
            loop.tick(i, i * loop.dt, 0.0)
        frame = source.poll()  # before: JSONDecodeError out of poll, every frame, never attached
        assert frame.status is LoopStatus.LIVE and frame.metadata == {}
        assert frame.tick is not None and int(frame.tick["seq"]) == 4
        source.close()
    finally:
        loop.hal.stop()
        loop.close()


READER = """
import sys, time
from framework.telemetry import TelemetryReader
reader = TelemetryReader(sys.argv[1])
print("attached", flush=True)
while True:
    reader.ticks.read(0)
    time.sleep(0.001)
"""


def test_a_reader_killed_while_attached_changes_nothing_for_the_loop(telemetry_name: str) -> None:
    loop = running_loop(telemetry_name)
    assert loop.telemetry is not None
    env = {**os.environ, "PYTHONPATH": str(CONFIGS.parent)}
    child = subprocess.Popen([sys.executable, "-c", READER, telemetry_name], stdout=subprocess.PIPE, text=True,
                             env=env)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "attached"
        for i in range(20):
            assert loop.tick(i, i * loop.dt, 0.0)
        child.send_signal(signal.SIGKILL)
        wait_until(lambda: child.poll() is not None)
        for i in range(20, 40):
            assert loop.tick(i, i * loop.dt, 0.0)
        reader = TelemetryReader(telemetry_name)  # the segment is still whole for the next reader
        result = reader.ticks.read(0, max_records=100)
        assert result.lost == [] and result.records["seq"].tolist() == list(range(40))
        assert np.all(np.isfinite(result.records["torque_cmd_nm"]))
        reader.close()
    finally:
        if child.poll() is None:
            child.kill()
        child.wait()
        loop.hal.stop()
        loop.close()

