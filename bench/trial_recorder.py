"""Recorder throughput and crash horizon. Prints one JSON object.

- Throughput: MCAP encode+write and read-back per tick, against a same-run baseline
  (publishing and reading the same ticks through the ring).
- Crash horizon: a 500 Hz synthetic producer and the recorder process, both SIGKILLed
  at seeded random moments; the horizon is the wall time between the kill and the last
  tick on disk (the ticks a crash costs). The recorder's own flush interval is the
  baseline it is compared with: the design promises a horizon of about one interval, and
  the crash tests in tests/trials/ keep only the timing-free half of that promise.

Usage: python bench/trial_recorder.py [--ticks 5000] [--kills 5] [--flush 0.25] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from framework.telemetry import TelemetryReader, TelemetryWriter  # noqa: E402
from framework.trial.mcap_io import TrialWriter, read_record  # noqa: E402
from framework.trial.model import RECORD_FILE  # noqa: E402
from tests.trials.synthetic import synthetic_ticks  # noqa: E402

#: A kill should cost at most this many flush intervals of data (1 in flight + slack).
TARGET_HORIZON_INTERVALS = 2.0


def throughput(n: int) -> dict[str, object]:
    ticks = synthetic_ticks(n, 500.0)
    name = f"bench{os.getpid()}"
    writer = TelemetryWriter(name, 1 << 14, {})
    reader = TelemetryReader(name)  # ring readers untrack their segment themselves
    start = time.perf_counter()
    for i in range(n):
        writer.ticks.publish(ticks[i])
    got = reader.ticks.read(0, max_records=n)
    ring_us = (time.perf_counter() - start) / n * 1e6
    reader.close()
    writer.close()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        start = time.perf_counter()
        record = TrialWriter(path, flush_interval_s=0.5)
        for block in range(0, n, 100):  # the recorder writes what each poll returned
            record.write_ticks(ticks[block:block + 100])
            record.maybe_flush()
        record.finish()
        write_us = (time.perf_counter() - start) / n * 1e6
        size = path.stat().st_size
        start = time.perf_counter()
        back = read_record(path)
        read_us = (time.perf_counter() - start) / n * 1e6
    return {
        "ticks": n, "ring_publish_read_us_per_tick": round(ring_us, 2),
        "mcap_write_us_per_tick": round(write_us, 1), "mcap_read_us_per_tick": round(read_us, 1),
        "write_vs_ring": round(write_us / ring_us, 1), "bytes_per_tick": round(size / n),
        "max_tick_rate_hz": round(1e6 / write_us), "read_back_ok": len(back.ticks) == len(got.records) == n,
    }


def _config(path: Path, name: str, flush_s: float) -> Path:
    path.write_text(
        f"device: {ROOT / 'configs/devices/ampro3.yaml'}\n"
        f"subject: {ROOT / 'configs/subjects/subject1.yaml'}\n"
        "hal: {mode: standin}\n"
        "controllers:\n"
        "  knee: {type: zero_torque}\n"
        "  ankle: {type: zero_torque}\n"
        "scheduler: {rate_hz: 500, realtime: true}\n"
        f"recording: {{flush_interval_s: {flush_s}}}\n"
        f"telemetry: {{name: {name}}}\n")
    return path


def one_kill(tmp: Path, delay_s: float, flush_s: float) -> dict[str, float]:
    """Producer + recorder in one process group, SIGKILL ``delay_s`` after the recorder
    attached; the horizon is kill time minus the last recorded tick's ``wall_ns``."""
    name = f"bk{os.getpid()}_{uuid.uuid4().hex[:6]}"
    config = _config(tmp / f"{name}.yaml", name, flush_s)
    producer = subprocess.Popen([sys.executable, "-m", "tests.trials.synthetic", name, "--rate", "500",
                                 "--seconds", str(delay_s + 30)], stdout=subprocess.PIPE, text=True,
                                cwd=ROOT, process_group=0)
    try:
        assert producer.stdout is not None
        if producer.stdout.readline().strip() != "ready":
            raise RuntimeError("synthetic producer did not start")
        recorder = subprocess.Popen([sys.executable, "-m", "framework.trial.recorder", str(config), "--dir",
                                     str(tmp / name), "--attach-timeout", "20"], stdout=subprocess.PIPE,
                                    stderr=subprocess.DEVNULL, text=True, cwd=ROOT,
                                    process_group=producer.pid)
        assert recorder.stdout is not None
        trial_dir = Path(recorder.stdout.readline().strip().split("=", 1)[1])
        if not recorder.stdout.readline().startswith("attached="):
            raise RuntimeError("recorder did not attach")
        time.sleep(delay_s)  # the kill moment (this is the measurement, not a wait)
        kill_ns = time.time_ns()
    finally:
        os.killpg(producer.pid, signal.SIGKILL)
        producer.wait()
    recorder.wait(timeout=30)
    data = read_record(trial_dir / RECORD_FILE)
    last_ns = int(data.ticks["wall_ns"][-1]) if len(data.ticks) else 0
    return {"delay_s": round(delay_s, 3), "ticks_on_disk": len(data.ticks),
            "horizon_ms": round((kill_ns - last_ns) / 1e6, 1)}


def crash_horizon(kills: int, flush_s: float, seed: int = 3) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    delays = rng.uniform(1.0, 2.5, kills)
    with tempfile.TemporaryDirectory() as tmp:
        runs = [one_kill(Path(tmp), float(d), flush_s) for d in delays]
    horizons = np.array([r["horizon_ms"] for r in runs])
    worst = float(horizons.max())
    return {"kills": kills, "flush_interval_ms": flush_s * 1e3, "runs": runs,
            "horizon_ms_max": worst, "horizon_ms_mean": round(float(horizons.mean()), 1),
            "horizon_over_flush_interval": round(worst / (flush_s * 1e3), 2),
            "target_horizon_intervals": TARGET_HORIZON_INTERVALS,
            "met": worst <= TARGET_HORIZON_INTERVALS * flush_s * 1e3}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=5000)
    parser.add_argument("--kills", type=int, default=5)
    parser.add_argument("--flush", type=float, default=0.25, help="recorder flush interval, s")
    parser.add_argument("--quick", action="store_true", help="a few seconds: 2000 ticks, one kill")
    args = parser.parse_args()
    if args.quick:
        args.ticks, args.kills = min(args.ticks, 2000), 1
    result = throughput(args.ticks)
    print(json.dumps({"bench": "trial_recorder", "quick": args.quick, **result,
                      "crash": crash_horizon(args.kills, args.flush),
                      "load_average_1min": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
