"""Rings a dead producer left in /dev/shm are reaped when the next writer starts, whatever
their names: unique names (tests, evaluations) are never claimed again, so reclaiming only
the same name let 21 GB of dead rings pile up on a shared machine (session 20)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from framework.telemetry import TelemetryWriter, index_path, reap_dead_rings, tick_ring_name

SHM = Path("/dev/shm")


def test_a_dead_producers_rings_are_reaped_by_the_next_writer(telemetry_name: str) -> None:
    dead = f"{telemetry_name}_dead"
    # a producer that dies without closing (os._exit: no cleanup), as a kill -9 would
    code = ("import os; from framework.telemetry import TelemetryWriter; "
            f"w = TelemetryWriter('{dead}', 64, {{}}); os._exit(0)")
    subprocess.run([sys.executable, "-c", code], check=True, env=os.environ.copy(), timeout=120)
    segment = tick_ring_name(dead)
    assert (SHM / segment).exists() and index_path(dead).exists()
    alive = TelemetryWriter(f"{telemetry_name}_alive", 64, {})  # another name: the reaper runs
    try:
        assert not (SHM / segment).exists() and not index_path(dead).exists()
        # a live producer's rings are left alone, even by a reaper that includes its own
        assert reap_dead_rings() == 0
        assert (SHM / tick_ring_name(f"{telemetry_name}_alive")).exists()
    finally:
        alive.close()


def test_an_index_being_written_or_foreign_is_left_alone(telemetry_name: str) -> None:
    path = index_path(f"{telemetry_name}_junk")
    path.write_text("{not json")
    other = index_path(f"{telemetry_name}_init")
    other.write_text(json.dumps({"ticks": "x", "events": "y", "pid": 1}))  # pid 1 is alive
    try:
        assert reap_dead_rings() == 0
        assert path.exists() and other.exists()
    finally:
        path.unlink()
        other.unlink()
