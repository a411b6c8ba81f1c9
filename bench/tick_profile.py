"""Where a 1 kHz simulated tick goes. Prints one JSON object.

The headless lockstep trial ``configs/sim_rubber_floor.yaml`` (force-sensing ID-CLF-QP on
the knee, 2 kHz plant, telemetry off) with the loop at 1 kHz, run three times:

- ``stages_us``: the loop's own per-stage timers (p50 / p99) of an unprofiled run, with
  ``tick_us`` (read to publish, the world excluded) and ``world_us`` (the lockstep world's
  advance: two plant steps per tick at 1 kHz) beside them.
- ``profile``: cProfile of a second run of the same trial: the top entries by own time
  (``top_tottime``) and by cumulative time (``top_cumtime``), in microseconds per tick
  (cProfile inflates small calls; read the ranking, not the absolute numbers).
- ``bench_stand``: the same stage timers on the bench-stand HAL (``configs/bench_stand.yaml``,
  ``hal.mode: standin``, two joint PDs) at 1 kHz in lockstep: the loop's own overhead with
  almost nothing behind the devices.
  ``bench_stand.profile``: cProfile of a second bench-stand run, top entries by own time.
- ``pack_ab``: the record packer alone on the sim trial's own tick snapshots (captured in a
  further 1 s run of the trial, 0.5 s with ``--quick``), the compiled writer (``pack_tick``) and the numpy packer
  (``pack_tick_numpy``, the same-run baseline) alternating per snapshot, with the count of
  snapshots whose bytes differ (must be 0) and of compiled-path fallbacks.
- ``paced_pack_ab``: the same two packers in place, in paced 1 kHz runs (``scheduler.realtime``,
  as a run is: every period starts with caches other processes used), of the bench stand and
  of the sim trial (1 s each, 0.3 s with ``--quick``); the tick's pack alternates compiled / numpy, each timed where it runs.
- ``plant_step_us`` against ``baseline_aba_us``: one plant step while walking with an ideal
  knee and a bare ``pinocchio.aba`` on the same model, timed interleaved in the same loop
  (``bench/sim_speed.py``'s measurement), and their ratio: the machine is shared, read ratios.

The loops publish to a real telemetry ring and poll a real mailbox (``--no-telemetry``: off),
as a run does, so ``publish`` includes the ring write.

Usage: python bench/tick_profile.py [--duration 5] [--samples 4000] [--top 25] [--quick] [--no-telemetry]
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from sim_speed import plant_steps, top_entries  # noqa: E402

import framework.loop as loop_module  # noqa: E402
from framework.config.loader import load_config  # noqa: E402
from framework.loop import ControlLoop  # noqa: E402
from framework.telemetry import pack as pack_module  # noqa: E402
from framework.telemetry.record import STAGES, empty_tick  # noqa: E402

CONFIG = ROOT / "configs" / "sim_rubber_floor.yaml"
BENCH_STAND = ROOT / "configs" / "bench_stand.yaml"
RATE_HZ = 1000.0


def lockstep(duration_s: float, profiler: cProfile.Profile | None = None, telemetry: bool = True,
             config_path: Path = CONFIG, snapshots: list[Any] | None = None) -> ControlLoop:
    """Tick the loop in lockstep (no pacing) for ``duration_s`` simulated seconds
    (``snapshots``: every tick's snapshot is appended, as the loop hands it to the packer)."""
    name = f"tp{os.getpid()}{uuid.uuid4().hex[:6]}"
    config = load_config(config_path, [f"duration_s={duration_s}", f"scheduler.rate_hz={RATE_HZ}",
                                       "scheduler.realtime=false", f"telemetry.name={name}"])
    loop = ControlLoop.from_config(config, telemetry=telemetry)
    if snapshots is not None:
        pack = loop_module.pack_tick

        def keep(rec: np.ndarray, blank: np.ndarray, tick: Any) -> None:
            snapshots.append(tick)
            pack(rec, blank, tick)

        loop_module.pack_tick = keep
    loop.services.start()
    loop.hal.start()
    try:
        if profiler is not None:
            profiler.enable()
        i = 0
        while loop.tick(i, i * loop.dt, 0.0):
            i += 1
    finally:
        if profiler is not None:
            profiler.disable()
        if snapshots is not None:
            loop_module.pack_tick = pack
        loop.hal.stop()
        loop.services.stop()
        loop.close()
    return loop


def pack_ab(snapshots: list[Any], blank: np.ndarray) -> dict[str, Any]:
    """The compiled writer and the numpy packer on the same snapshots, alternating."""
    compiled_rec, numpy_rec = empty_tick(), empty_tick()
    compiled = getattr(pack_module, "pack_tick_numpy", None) is not None
    fast, ref = pack_module.pack_tick, getattr(pack_module, "pack_tick_numpy", pack_module.pack_tick)
    times = {"compiled": np.zeros(len(snapshots)), "numpy": np.zeros(len(snapshots))}
    differ = 0
    clock = time.perf_counter
    for i, tick in enumerate(snapshots):
        order = ((fast, compiled_rec, "compiled"), (ref, numpy_rec, "numpy"))
        for fn, rec, name in order if i % 2 else order[::-1]:
            t0 = clock()
            fn(rec, blank, tick)
            times[name][i] = (clock() - t0) * 1e6
        differ += compiled_rec.tobytes() != numpy_rec.tobytes()
    views = pack_module._views(compiled_rec, blank)
    return {"snapshots": len(snapshots), "has_compiled": compiled, "compiled_us": pct(times["compiled"]),
            "numpy_us": pct(times["numpy"]), "bytes_differ": differ,
            "fallbacks": int(getattr(views, "fallbacks", 0)),
            "ratio_p50": round(float(np.median(times["numpy"]) / max(np.median(times["compiled"]), 1e-9)), 3)}


def paced_pack_ab(config_path: Path, duration_s: float) -> dict[str, Any]:
    """A paced run whose ticks pack alternately with the compiled writer and with numpy."""
    if getattr(pack_module, "pack_tick_numpy", None) is None:
        return {"has_compiled": False}
    name = f"tp{os.getpid()}{uuid.uuid4().hex[:6]}"
    config = load_config(config_path, [f"duration_s={duration_s}", f"scheduler.rate_hz={RATE_HZ}",
                                       "scheduler.realtime=true", f"telemetry.name={name}", "telemetry.capacity=4096"])
    times: dict[str, list[float]] = {"compiled": [], "numpy": []}
    clock = time.perf_counter
    writers = {"compiled": pack_module.pack_tick, "numpy": pack_module.pack_tick_numpy}
    original = loop_module.pack_tick

    def alternate(rec: np.ndarray, blank: np.ndarray, tick: Any) -> None:
        which = "compiled" if len(times["compiled"]) <= len(times["numpy"]) else "numpy"
        pack_module.use_compiled_writer(rec, blank, which == "compiled")
        t0 = clock()
        writers[which](rec, blank, tick)
        times[which].append((clock() - t0) * 1e6)

    loop = ControlLoop.from_config(config)
    loop.use_record_buffer(False)  # the bench stand packs through the record buffer otherwise: this times pack_tick
    loop_module.pack_tick = alternate
    try:
        summary = loop.run()
    finally:
        loop_module.pack_tick = original
        loop.close()
    # the first 50 ticks of each are start-up (imports, first calls), not the steady state
    compiled, numpy_ = np.array(times["compiled"][50:]), np.array(times["numpy"][50:])
    return {"ticks": summary["ticks"], "overruns": summary["overruns"], "compiled_us": pct(compiled),
            "numpy_us": pct(numpy_),
            "ratio_p50": round(float(np.median(numpy_) / max(np.median(compiled), 1e-9)), 3) if compiled.size else None}


def pct(values: np.ndarray) -> dict[str, float]:
    p50, p99 = np.percentile(values, [50, 99]).tolist() if values.size else (0.0, 0.0)
    return {"p50": round(p50, 2), "p99": round(p99, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=5.0, help="simulated seconds per run")
    parser.add_argument("--samples", type=int, default=4000, help="plant steps timed")
    parser.add_argument("--top", type=int, default=25, help="profile entries listed")
    parser.add_argument("--quick", action="store_true", help="1.5 s runs, 1000 plant steps (<= 15 s)")
    parser.add_argument("--no-telemetry", action="store_true", help="no ring, no mailbox (publish = pack only)")
    args = parser.parse_args()
    telemetry = not args.no_telemetry
    if args.quick:
        args.duration, args.samples = min(args.duration, 1.5), min(args.samples, 1000)

    wall0 = time.perf_counter()
    loop = lockstep(args.duration, telemetry=telemetry)
    run_wall_s = time.perf_counter() - wall0
    valid = loop.stats.valid()
    stages = loop.stats.stages_us[valid]
    ticks = int(stages.shape[0])
    stage_us = {name: pct(stages[:, k]) for k, name in enumerate(STAGES)}
    world = loop.world_us[valid]

    stand = lockstep(args.duration, telemetry=telemetry, config_path=BENCH_STAND)
    stand_stages = stand.stats.stages_us[stand.stats.valid()]
    bench_stand = {"ticks": int(stand_stages.shape[0]),
                   "stages_us": {name: pct(stand_stages[:, k]) for k, name in enumerate(STAGES)},
                   "tick_us": pct(stand_stages.sum(axis=1))}
    stand_profiler = cProfile.Profile()
    profiled_stand = lockstep(args.duration, stand_profiler, telemetry=telemetry, config_path=BENCH_STAND)
    stand_ticks = max(int(profiled_stand.stats.count), 1)
    bench_stand["profile"] = {"ticks": stand_ticks,
                              "top_tottime": top_entries(stand_profiler, stand_ticks, "tottime_us_per_tick", args.top)}
    # the snapshots come from a run of their own: keeping every tick's frames alive
    # (~100 000 objects) slows the garbage collector and with it the timed run's stages
    snapshots: list[Any] = []
    side_s = 0.5 if args.quick else 1.0
    captured = lockstep(min(args.duration, side_s), telemetry=False, snapshots=snapshots)
    packing = pack_ab(snapshots, captured.blank)
    paced_s = 0.3 if args.quick else 1.0  # paced: wall time, and on a loaded machine more
    paced = {"bench_stand": paced_pack_ab(BENCH_STAND, min(args.duration, paced_s)),
             "sim": paced_pack_ab(CONFIG, min(args.duration, paced_s))}

    profiler = cProfile.Profile()
    profiled = lockstep(args.duration, profiler, telemetry=telemetry)
    profiled_ticks = max(int(profiled.stats.count), 1)
    profiled.close()

    times = plant_steps(args.samples)
    step, aba = pct(times["step"]), pct(times["aba"])
    print(json.dumps({
        "bench": "tick_profile", "quick": args.quick, "rate_hz": RATE_HZ, "ticks": ticks, "telemetry": telemetry,
        "simulated_s": round(ticks / RATE_HZ, 3), "wall_s": round(run_wall_s, 3),
        "real_time_factor": round(ticks / RATE_HZ / run_wall_s, 3),
        "stages_us": stage_us,
        "tick_us": pct(stages.sum(axis=1)),
        "world_us": pct(world),
        "bench_stand": bench_stand,
        "pack_ab": packing,
        "paced_pack_ab": paced,
        "targets": {"tick_us_p99": 150.0, "publish_us_p99": 10.0, "safety_us_p99": 10.0,
                    "bench_stand_tick_us_p50": 30.0},
        "plant_step_us": step, "baseline_aba_us": aba,
        "plant_step_over_aba": round(step["p50"] / aba["p50"], 2),
        "human_wrench_us": pct(times["human"]),
        "profile": {
            "ticks": profiled_ticks,
            "top_tottime": top_entries(profiler, profiled_ticks, "tottime_us_per_tick", args.top),
            "top_cumtime": top_entries(profiler, profiled_ticks, "cumtime_us_per_tick", args.top),
        },
    }))


if __name__ == "__main__":
    main()
