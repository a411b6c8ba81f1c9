"""Loop timing at 1 kHz on the bench-stand HAL: lateness percentiles, achieved
rate and overruns, idle and with a reader process draining the telemetry ring.

The idle run is the same-run baseline for the run with a reader attached.
Usage: python bench/loop_jitter.py [--seconds 30] [--rate 1000] [--priority 50] [--cpu 1] [--quick]
(``--quick``: 1 s runs, plain time-sharing unless ``--priority`` is given: a smoke run.)

A control loop on a shared machine is run with its real-time settings (SCHED_FIFO priority,
CPU affinity, gc.freeze), as on the prosthesis computer; `--priority 0` measures the plain
time-sharing scheduler instead. The JSON says which settings were applied.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from framework.config import load_config  # noqa: E402
from framework.config.models import RealtimeSettings  # noqa: E402
from framework.loop import ControlLoop  # noqa: E402
from framework.scheduler import (  # noqa: E402
    Scheduler,
    TimingStats,
    apply_realtime_settings,
    restore_realtime_state,
    save_realtime_state,
)
from framework.telemetry import RingError, TelemetryReader  # noqa: E402


def reader_process(name: str, stop_after_s: float, out: mp.Queue) -> None:
    deadline = time.monotonic() + 30
    reader = None
    while reader is None:
        try:
            reader = TelemetryReader(name)
        except RingError:
            if time.monotonic() > deadline:
                out.put({"error": "ring never appeared"})
                return
            time.sleep(0.01)
    out.put("attached")
    next_seq, got, lost = 0, 0, 0
    end = time.monotonic() + stop_after_s
    while time.monotonic() < end and not reader.ticks.producer_closed:
        result = reader.ticks.read(next_seq)
        got += len(result.records)
        lost += len(result.lost)
        next_seq = result.next_seq
        time.sleep(0.02)  # a recorder-like reader: batches every 20 ms
    out.put({"read": got, "lost": lost})


def bare_run(seconds: float, rate: float, priority: int, cpu: int | None) -> dict[str, object]:
    """Same-run machine floor: the same scheduler and real-time settings with a no-op tick,
    and the largest gaps a pure spin loop sees (the VM being descheduled shows up here)."""
    settings = RealtimeSettings(priority=priority or None, cpu_affinity=[cpu] if cpu is not None else None)
    saved = save_realtime_state()
    apply_realtime_settings(settings)
    try:
        scheduler = Scheduler(rate, realtime=True)
        lateness: list[float] = []
        scheduler.run(lambda i, t, late: lateness.append(late) is None, int(seconds * rate))
        gaps = []
        spin_s = min(2.0, seconds)
        start = last = time.perf_counter()
        while last - start < spin_s:
            now = time.perf_counter()
            gaps.append(now - last)
            last = now
    finally:
        restore_realtime_state(saved)
    gap_us = np.array(gaps) * 1e6
    return {"lateness_us": TimingStats.percentiles(np.array(lateness)), "overruns": scheduler.stats.overruns,
            "spin_gaps_over_50us_per_s": float((gap_us > 50).sum() / spin_s), "spin_gap_max_us": float(gap_us.max())}


def one_run(seconds: float, rate: float, with_reader: bool, priority: int, cpu: int | None) -> dict[str, object]:
    name = f"jit{os.getpid()}{uuid.uuid4().hex[:6]}"
    rt = [f"scheduler.rt.priority={priority}"] if priority > 0 else []
    if cpu is not None:
        rt.append(f"scheduler.rt.cpu_affinity=[{cpu}]")
    config = load_config(ROOT / "configs" / "bench_stand.yaml",
                         [f"scheduler.rate_hz={rate}", "scheduler.realtime=true", f"duration_s={seconds}",
                          f"telemetry.name={name}", *rt])
    loop = ControlLoop.from_config(config)
    reader_info: dict[str, object] = {}
    proc = None
    queue: mp.Queue = mp.get_context("spawn").Queue()
    if with_reader:
        proc = mp.get_context("spawn").Process(target=reader_process, args=(name, seconds + 5, queue))
        proc.start()
        if queue.get(timeout=60) != "attached":  # time only with the reader reading
            raise RuntimeError("reader process did not attach")
    try:
        summary = loop.run()
    finally:
        loop.close()
    if proc is not None:
        reader_info = queue.get(timeout=30)
        proc.join(10)
    return {
        "ticks": summary["ticks"],
        "target_rate_hz": summary["target_rate_hz"],
        "rate_hz": summary["rate_hz"],
        "rate_error_pct": 100.0 * (summary["rate_hz"] - rate) / rate,
        "rate_error_hz": summary["rate_hz"] - rate,
        "overruns": summary["overruns"],
        "lateness_us": summary["lateness_us"],
        "tick_us_p50": {k: v["p50"] for k, v in summary["stages_us"].items()},
        "tick_us_p99": {k: v["p99"] for k, v in summary["stages_us"].items()},
        "realtime": summary.get("realtime"),
        **({"reader": reader_info} if reader_info else {}),
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--priority", type=int, default=None,
                        help="SCHED_FIFO priority, 0 = none (default 50; 0 with --quick)")
    parser.add_argument("--cpu", type=int, default=None, help="pin the loop to this CPU")
    parser.add_argument("--quick", action="store_true", help="1 s runs: a smoke run, not a measurement")
    args = parser.parse_args()
    if args.priority is None:
        args.priority = 0 if args.quick else 50
    if args.quick:
        args.seconds = min(args.seconds, 1.0)
    floor = bare_run(min(args.seconds, 10.0), args.rate, args.priority, args.cpu)
    idle = one_run(args.seconds, args.rate, False, args.priority, args.cpu)
    with_reader = one_run(args.seconds, args.rate, True, args.priority, args.cpu)
    p99_idle = idle["lateness_us"]["p99"]  # type: ignore[index]
    p99_reader = with_reader["lateness_us"]["p99"]  # type: ignore[index]
    print(json.dumps({
        "benchmark": "loop_jitter", "quick": args.quick, "seconds": args.seconds, "rate_hz": args.rate,
        "priority": args.priority, "cpu": args.cpu, "loadavg_1min": os.getloadavg()[0],
        "machine_floor": floor, "idle": idle, "with_reader": with_reader,
        "p99_ratio_idle_vs_floor": idle["lateness_us"]["p99"] / floor["lateness_us"]["p99"]  # type: ignore[index]
        if floor["lateness_us"]["p99"] else None,  # type: ignore[index]
        "p99_ratio_reader_vs_idle": p99_reader / p99_idle if p99_idle else None,
        "targets": {"p99_lateness_us": 50.0, "rate_error_pct": 0.1},
    }))


if __name__ == "__main__":
    main()
