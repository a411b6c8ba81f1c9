"""friction_model none vs device: falls, safety actions by kind, knee RMSE (docs/decisions/
control.md, "Friction in the QP's model"; its criterion was written before these runs).

    .venv/bin/python docs/results/model_check/friction_runs.py > docs/results/model_check/friction_runs_40s.json
    .venv/bin/python docs/results/model_check/friction_runs.py --knee-ankle \
        > docs/results/model_check/friction_runs_knee_ankle_40s.json

40 s lockstep runs of configs/sim_<terrain>.yaml, seeds 1-3, normative and optimized gait, the
configs' knee controller (force-sensing id_clf_qp) with the option off and on. One JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

from framework.config.loader import load_config
from framework.loop import ControlLoop
from framework.trial.executors import REPORTED_KINDS, SAFETY_KINDS

REPO = Path(__file__).resolve().parents[3]
TERRAINS = ("rubber_floor", "sidewalk", "grass", "track")
GAITS = {"normative": [], "optimized": ["gait=optimized_subject1_multicontact"]}


def run(terrain: str, gait: str, seed: int, friction: str, duration: float, extra: list[str],
        knee_ankle: bool = False) -> dict[str, Any]:
    # knee_ankle: the knee-ankle QP (ankle slot) and its fallback pair's knee QP both get the option
    slots = ("ankle", "knee") if knee_ankle else ("knee",)
    name = f"sim_knee_ankle_{terrain}.yaml" if knee_ankle else f"sim_{terrain}.yaml"
    config = load_config(REPO / "configs" / name, [
        *GAITS[gait], *extra, f"sim.seed={seed}",
        *(f"controllers.{s}.params.friction_model={friction}" for s in slots),
        f"duration_s={duration}", "scheduler.realtime=false", "dashboard.enabled=false",
        "recording.enabled=false", "telemetry.name=frictionqp"])
    loop = ControlLoop.from_config(config, telemetry=False)
    world = next(s.world for s in loop.services if getattr(s, "name", "") == "sim")
    # which active controllers carry the friction term (a check that the override reached them)
    modelled = {s: type(loop.manager.slots[s].active).__name__ for s in slots
                if getattr(loop.manager.slots[s].active, "friction", None) is not None}
    seen: list[tuple[str, str]] = []
    drain0 = world.drain_events

    def drain() -> list[tuple[str, str]]:
        events = drain0()
        seen.extend(events)
        return events

    world.drain_events = drain
    try:
        summary = loop.run()
    finally:
        loop.close()
    kinds = Counter(str(e.get("kind", "")) for e in summary.get("safety_events", []))
    rmse = summary.get("walking", {}).get("knee_rmse_rad", {})
    return {"terrain": terrain, "gait": gait, "seed": seed, "friction_model": friction,
            "friction_in": modelled, "falls": [d for k, d in seen if k in ("fall", "fall_warning")],
            "stop_reason": summary.get("stop_reason", ""), "duration_s": summary.get("duration_s"),
            "safety_actions": sum(v for k, v in kinds.items() if k in SAFETY_KINDS),
            "by_kind": {k: v for k, v in sorted(kinds.items()) if k in REPORTED_KINDS},
            "knee_rmse_stance": rmse.get("stance"), "knee_rmse_swing": rmse.get("swing")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--terrain", action="append", choices=TERRAINS)
    ap.add_argument("--set", action="append", default=[], help="a config override for every run")
    ap.add_argument("--knee-ankle", action="store_true",
                    help="configs/sim_knee_ankle_<terrain>.yaml, their normative gait only")
    args = ap.parse_args()
    t0 = time.perf_counter()
    runs = []
    for terrain in args.terrain or TERRAINS:
        for gait in ("normative",) if args.knee_ankle else tuple(GAITS):
            for seed in args.seeds:
                for friction in ("none", "device"):
                    r = run(terrain, gait, seed, friction, args.duration, args.set, args.knee_ankle)
                    print(json.dumps(r), file=sys.stderr, flush=True)
                    runs.append(r)
    print(json.dumps({"duration_s": args.duration, "overrides": args.set, "knee_ankle": args.knee_ankle, "runs": runs,
                      "wall_s": round(time.perf_counter() - t0, 1)}))


if __name__ == "__main__":
    main()
