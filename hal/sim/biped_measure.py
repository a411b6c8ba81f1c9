"""The 40 s acceptance run of the bipedal human (docs/decisions/biped.md), and the scripted
human beside it on the same prosthesis configuration.

``python -m hal.sim.biped_measure [seconds] [--set path=value ...]`` runs
configs/sim_biped_rubber_floor.yaml in lockstep (and, with ``--scripted``, the same file with
``sim.human.type: scripted``) and prints one JSON object per run: simulated time reached, the
fall (if any), prosthesis heel strikes, the human's strides and steps, forward distance, the
prosthesis knee tracking RMSE in stance and swing (all ticks after the first second), and the
loop's safety events by kind. Nothing is tuned here: it measures.
"""

from __future__ import annotations

import json
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from framework.config.loader import load_config
from framework.loop import ControlLoop
from framework.signals import Domain
from framework.trial.executors import REPORTED_KINDS

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sim_biped_rubber_floor.yaml"


def measure(seconds: float, overrides: list[str] | None = None) -> dict[str, Any]:
    config = load_config(CONFIG, [f"duration_s={seconds}", *(overrides or [])])
    loop = ControlLoop.from_config(config, telemetry=False)
    world = loop.services.get("sim").world  # type: ignore[union-attr]
    start = time.perf_counter()
    rows: list[tuple[int, float, float]] = []
    kinds: Counter[str] = Counter()
    fall = ""
    seen = 0
    x0 = float(world.plant.q[0])
    loop.services.start()
    loop.hal.start()
    try:
        for i in range(round(seconds / loop.dt)):
            keep = loop.tick(i, i * loop.dt, 0.0)
            rec = loop.rec
            rows.append((int(rec["domain"]), float(rec["joint_pos_rad"][0]), float(rec["desired_rad"][0])))
            for event in loop.events[seen:]:
                kinds[str(event["kind"])] += 1
                if event["kind"] == "fall" and not fall:
                    fall = str(event["detail"])
            seen = len(loop.events)
            if not keep or fall:
                break
    finally:
        loop.hal.stop()
        loop.services.stop()
    data = np.array(rows)
    settled = data[int(1.0 / loop.dt):]
    rmse: dict[str, float | None] = {}
    for name, dom in (("stance", Domain.STANCE), ("swing", Domain.NON_STANCE)):
        m = settled[:, 0] == int(dom) if settled.size else np.zeros(0, dtype=bool)
        rmse[name] = float(np.sqrt(np.mean((settled[m, 1] - settled[m, 2]) ** 2))) if m.any() else None
    human = world.human
    return {
        "human": config.sim.human.type, "seconds_asked": seconds, "reached_s": round(world.t, 3),
        "fall": fall, "prosthesis_foot_strikes": world.foot_strikes, "human_strides": human.steps(),
        "human_foot_strikes": getattr(human, "human_strikes", None),
        "last_stride_s": round(human.stride_t[-1], 3) if getattr(human, "stride_t", None) else None,
        "distance_m": round(float(world.plant.q[0]) - x0, 3),
        "knee_rmse_rad": rmse,
        "safety_events": {k: v for k, v in sorted(kinds.items()) if k in REPORTED_KINDS},
        "wall_s": round(time.perf_counter() - start, 1),
    }


def main(argv: list[str]) -> None:
    seconds = float(argv[0]) if argv and not argv[0].startswith("-") else 40.0
    sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    print(json.dumps(measure(seconds, sets)))
    if "--scripted" in argv:
        print(json.dumps(measure(seconds, [*sets, "sim.human.type=scripted", "sim.human.params={}"])))


if __name__ == "__main__":
    main(sys.argv[1:])
