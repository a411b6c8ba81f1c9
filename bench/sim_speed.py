"""Speed of the simulated world. Prints one JSON object.

- ``real_time_factor``: simulated seconds per wall second of the headless
  trial ``configs/sim_rubber_floor.yaml`` (force-sensing ID-CLF-QP, 166 Hz
  loop, 2 kHz plant), telemetry off.
- ``plant_step_us``: one plant step (contact over all 101 cells, ABA,
  friction, stops) while walking, p50 / p99.
- Baseline measured in the same run: a bare ``pinocchio.aba`` call on the same
  model (``baseline_aba_us``) and the ratio, since absolute times move with the
  machine's load and ratios hold.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

ROOT = Path(__file__).resolve().parents[1]


def plant_steps(samples: int) -> tuple[np.ndarray, np.ndarray]:
    from framework.config.loader import load_config
    from hal.sim.normative import angle_rad
    from hal.sim.walker import ScriptedHuman
    from hal.sim.world import SimWorld

    config = load_config(ROOT / "configs" / "sim_rubber_floor.yaml", check_plugins=False)
    world = SimWorld.from_config(config)
    human = world.human
    assert isinstance(human, ScriptedHuman)
    plant = world.plant
    dt = 1.0 / config.sim.plant_rate_hz
    step_us = np.empty(samples)
    aba_us = np.empty(samples)
    clock = time.perf_counter
    for i in range(samples):
        t = i * dt
        if i % 12 == 0:  # an ideal knee at control rate keeps it walking
            s = human.phase(t)
            for name, index in (("knee", 3), ("ankle", 4)):
                target = float(angle_rad(name, s))
                plant.set_command(name, 400.0 * (target - plant.q[index]) - 15.0 * plant.qd[index])
        human.wrench(t, plant.q, plant.qd, plant.contact.fz, plant.socket_wrench)
        t0 = clock()
        plant.step(dt)
        t1 = clock()
        pin.aba(plant.model, plant.data, plant.q, plant.qd, plant.tau, plant.fext)
        t2 = clock()
        step_us[i] = (t1 - t0) * 1e6
        aba_us[i] = (t2 - t1) * 1e6
    return step_us, aba_us


def trial(duration_s: float) -> dict[str, float]:
    from framework.config.loader import load_config
    from framework.loop import ControlLoop

    config = load_config(ROOT / "configs" / "sim_rubber_floor.yaml", [f"duration_s={duration_s}"])
    loop = ControlLoop.from_config(config, telemetry=False)
    t0 = time.perf_counter()
    summary = loop.run()
    wall = time.perf_counter() - t0
    loop.close()
    walking = summary.get("walking", {})
    return {"simulated_s": float(summary["duration_s"]), "wall_s": wall,
            "real_time_factor": float(summary["duration_s"]) / wall,
            "steps": walking.get("steps", 0), "falls": walking.get("falls", 0)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=10.0, help="simulated trial seconds")
    parser.add_argument("--samples", type=int, default=8000, help="plant steps timed")
    args = parser.parse_args()
    step_us, aba_us = plant_steps(args.samples)
    result = trial(args.duration)
    p50, p99 = (float(v) for v in np.percentile(step_us, [50, 99]))
    a50 = float(np.percentile(aba_us, 50))
    print(json.dumps({
        "real_time_factor": round(result["real_time_factor"], 3),
        "trial": {k: round(v, 3) if isinstance(v, float) else v for k, v in result.items()},
        "plant_step_us": {"p50": round(p50, 2), "p99": round(p99, 2)},
        "plant_real_time_factor": round(1e6 / 2000.0 / p50, 2),
        "baseline_aba_us": {"p50": round(a50, 2)},
        "plant_step_over_aba": round(p50 / a50, 2),
        "target_real_time_factor": 5.0,
    }))


if __name__ == "__main__":
    main()
