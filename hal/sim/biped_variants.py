"""The biped human's variant comparison (docs/decisions/biped.md, "Third step: the variants
on the fixed contact"): every switch of :class:`hal.sim.biped_human.BipedControllerConfig`
that an earlier step measured, at the value its reason fixes, run on seeds 1-3 and ranked by
the criterion written in biped.md before the runs.

``python -m hal.sim.biped_variants [seconds] [--only name,...] [--seeds 1,2,3] [--workers N]`` prints one JSON
object per run (as :func:`hal.sim.biped_measure.measure`, plus ``variant``, ``seed`` and the
criterion's ``walking_s``) and then the ranking. Nothing is tuned here: it measures.
"""

from __future__ import annotations

import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from typing import Any

#: One gait stride of the optimised gait [s] (both domains; biped.md).
GAIT_STRIDE_S = 1.43
#: Sums of walking time closer than this are a tie (then strides, then distance decide).
TIE_S = 0.3

_C = "sim.human.params.controller."
#: biped4's switches, off (the earlier variants stay what they were when the default moved).
_OFF = [f"{_C}weight_acceptance_fraction=0.0", f"{_C}preswing_gains=false", f"{_C}push_off=false",
        f"{_C}transfer_speed_feedback=false", f"{_C}swing_time_floor=none", f"{_C}prosthesis_step_bound=false",
        f"{_C}hip_extension_nm_per_rad=0.0"]
#: The first step's controller: joint PDs, the gait's foot placement, no waiting, the gait's
#: torques as feedforward.
_PD = [f"{_C}wbc=false", f"{_C}wait_for_knee=false", f"{_C}foot_placement=gait", f"{_C}feedforward=1.0",
       f"{_C}weight_transfer_fraction=0.0", *_OFF]
#: The second step's default: the stance QP, capture-point placement, waiting for the knee.
_QP = [f"{_C}wbc=true", f"{_C}wait_for_knee=true", f"{_C}foot_placement=capture", f"{_C}feedforward=1.0",
       f"{_C}weight_transfer_fraction=0.0", *_OFF]

#: name -> overrides, each complete over the switches above (the runs do not depend on the
#: shipped default). "default" is the second step's default, the one shipped before biped3.
VARIANTS: dict[str, list[str]] = {
    "default": _QP,
    "pd": _PD,
    "pd+normalise_step": [*_PD, f"{_C}normalise_step=true"],
    "pd+phase_time": [*_PD, f"{_C}phase=time"],
    "pd+min_domain_0.9": [*_PD, f"{_C}min_domain_fraction=0.9"],
    "pd+c_d_0": [*_PD, f"{_C}c_d=0.0"],
    "pd+clearance_0": [*_PD, f"{_C}swing_clearance_m=0.0"],
    "pd+clearance_feedback": [*_PD, f"{_C}clearance_feedback=true"],
    "pd+push_off_hold": [*_PD, f"{_C}push_off_hold=true"],
    "pd+no_stance_ankle_tracking": [*_PD, f"{_C}stance_ankle_tracking=false"],
    "pd+feedforward_0": [*_PD, f"{_C}feedforward=0.0"],
    "pd+swing_ik": [*_PD, f"{_C}swing_ik=true"],
    "pd+swing_ik+vaulting": [*_PD, f"{_C}swing_ik=true", f"{_C}vaulting_m=0.02"],
    "pd+vaulting": [*_PD, f"{_C}vaulting_m=0.02"],
    "pd+capture": [*_PD, f"{_C}foot_placement=capture"],
    "pd+hip_extension": [*_PD, f"{_C}hip_extension_nm_per_rad=400"],
    "pd+wait": [*_PD, f"{_C}wait_for_knee=true"],
    "pd+wait+capture": [*_PD, f"{_C}wait_for_knee=true", f"{_C}foot_placement=capture"],
    "pd+all_three": [*_PD, f"{_C}wait_for_knee=true", f"{_C}foot_placement=capture",
                     f"{_C}hip_extension_nm_per_rad=400"],
    "qp": [*_QP, f"{_C}wait_for_knee=false", f"{_C}foot_placement=gait"],
    "qp+capture": [*_QP, f"{_C}wait_for_knee=false"],
    "qp+wait": [*_QP, f"{_C}foot_placement=gait"],
    "default+wait_behind_foot_only": [*_QP, f"{_C}wait_behind_foot_only=true"],
    # biped3's first adoption (the first of the ranking above on main 7ce1337) and its fixes;
    # "adopted+weight_transfer" is the default since the second run (after merging 0e08bed)
    "adopted": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.0"],
    "adopted+torso_needs_load": [*_PD, f"{_C}feedforward=0.0", f"{_C}torso_needs_load=true",
                                 f"{_C}weight_transfer_fraction=0.0"],
    "adopted+weight_transfer": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.5"],
    "adopted+speed": [*_PD, f"{_C}feedforward=0.0", f"{_C}stance_speed_feedback=true",
                      f"{_C}weight_transfer_fraction=0.0"],
    "adopted+weight_transfer+speed": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.5",
                                      f"{_C}stance_speed_feedback=true"],
    "adopted+weight_transfer+push_off": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.5",
                                         f"{_C}push_off=true"],
    "adopted+weight_transfer+phase_needs_contact": [*_PD, f"{_C}feedforward=0.0",
                                                    f"{_C}weight_transfer_fraction=0.5",
                                                    f"{_C}phase_needs_contact=true"],
    "adopted+weight_transfer+capture": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.5",
                                        f"{_C}foot_placement=capture"],
    "adopted+weight_transfer+hip_extension": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.5",
                                              f"{_C}hip_extension_nm_per_rad=400"],
    # biped4 (biped.md "Fourth step"): judged on seeds 1-3 and 4-6 against adopted+weight_transfer;
    # "biped4" (= "adopted+weight_transfer+acceptance+preswing") was its first adoption,
    # "biped4+push_off" its second and "biped4p+hip_extension" its third, the default since
    "biped4": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.5",
               f"{_C}weight_acceptance_fraction=0.1", f"{_C}preswing_gains=true", f"{_C}swing_time_floor=none"],
    **{f"biped4+{k}": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.5",
                       f"{_C}weight_acceptance_fraction=0.1", f"{_C}preswing_gains=true",
                       f"{_C}swing_time_floor=none", f"{_C}{v}"]
       for k, v in (("push_off", "push_off=true"), ("hip_extension", "hip_extension_nm_per_rad=400"),
                    ("capture", "foot_placement=capture"), ("speed", "stance_speed_feedback=true"),
                    ("phase_needs_contact", "phase_needs_contact=true"), ("torso_needs_load", "torso_needs_load=true"),
                    ("push", "transfer_speed_feedback=true"), ("c_d_0", "c_d=0.0"), ("swing_ik", "swing_ik=true"),
                    ("step_bound", "prosthesis_step_bound=true"))},
    **{f"biped4p+{k}": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.5",
                        f"{_C}weight_acceptance_fraction=0.1", f"{_C}preswing_gains=true", f"{_C}push_off=true",
                        *[f"{_C}{x}" for x in v]]
       for k, v in (("wait", ["wait_for_knee=true"]),
                    ("wait_behind", ["wait_for_knee=true", "wait_behind_foot_only=true"]),
                    ("min_domain_0.9", ["min_domain_fraction=0.9"]), ("clearance_feedback", ["clearance_feedback=true"]),
                    ("vaulting", ["vaulting_m=0.02"]), ("push_off_hold", ["push_off_hold=true"]),
                    ("no_stance_ankle_tracking", ["stance_ankle_tracking=false"]),
                    ("normalise_step", ["normalise_step=true"]), ("clearance_0", ["swing_clearance_m=0.0"]),
                    ("hip_extension", ["hip_extension_nm_per_rad=400"]), ("push", ["transfer_speed_feedback=true"]),
                    ("phase_needs_contact", ["phase_needs_contact=true"]), ("c_d_0", ["c_d=0.0"]),
                    ("wbc", ["wbc=true"]), ("step_bound", ["prosthesis_step_bound=true"]),
                    ("floor_ps", ["swing_time_floor=prosthesis_stance"]), ("speed", ["stance_speed_feedback=true"]))},
    "biped4+floor_ps": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.5",
                        f"{_C}weight_acceptance_fraction=0.1", f"{_C}preswing_gains=true",
                        f"{_C}swing_time_floor=prosthesis_stance"],
    "biped4+floor_both": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.5",
                          f"{_C}weight_acceptance_fraction=0.1", f"{_C}preswing_gains=true",
                          f"{_C}swing_time_floor=both"],
    "adopted+weight_transfer+acceptance": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.5",
                                           f"{_C}weight_acceptance_fraction=0.1"],
    "adopted+weight_transfer+push": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.5",
                                     f"{_C}transfer_speed_feedback=true"],
    "adopted+weight_transfer+acceptance+push": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.5",
                                                f"{_C}weight_acceptance_fraction=0.1",
                                                f"{_C}transfer_speed_feedback=true"],
    "adopted+weight_transfer+preswing": [*_PD, f"{_C}feedforward=0.0", f"{_C}weight_transfer_fraction=0.5",
                                         f"{_C}preswing_gains=true"],
    "adopted+weight_transfer+acceptance+preswing": [*_PD, f"{_C}feedforward=0.0",
                                                    f"{_C}weight_transfer_fraction=0.5",
                                                    f"{_C}weight_acceptance_fraction=0.1",
                                                    f"{_C}preswing_gains=true"],
    "adopted+both": [*_PD, f"{_C}feedforward=0.0", f"{_C}torso_needs_load=true",
                     f"{_C}weight_transfer_fraction=0.5"],
}


def walking_s(run: dict[str, Any]) -> float:
    """The criterion's walking time of a run: the time reached (the fall, or the run's end),
    but no later than one gait stride after its last completed human stride (a body that
    stands is credited only while it strides)."""
    last = run["last_stride_s"] or 0.0
    return float(min(run["reached_s"], last + GAIT_STRIDE_S))


def _one(job: tuple[str, int, float, list[str]]) -> dict[str, Any]:
    from hal.sim.biped_measure import measure

    name, seed, seconds, extra = job
    run = measure(seconds, [f"sim.seed={seed}", *VARIANTS[name], *extra])
    run = {"variant": name, "seed": seed, **run}
    run["walking_s"] = round(walking_s(run), 3)
    return run


def _nice() -> None:
    os.nice(10)


def rank(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per variant: sum of walking time, strides, distance, falls over its seeds, best first
    (sums within ``TIE_S`` of each other ordered by strides, then distance)."""
    by: dict[str, list[dict[str, Any]]] = {}
    for r in runs:
        by.setdefault(r["variant"], []).append(r)
    rows = [{"variant": k, "walking_s": round(sum(r["walking_s"] for r in v), 3),
             "strides": sum(r["human_strides"] for r in v),
             "distance_m": round(sum(r["distance_m"] for r in v), 3),
             "falls": sum(bool(r["fall"]) for r in v),
             "reached_s": round(sum(r["reached_s"] for r in v), 3)} for k, v in by.items()]
    rows.sort(key=lambda r: (-r["walking_s"], -r["strides"], -r["distance_m"]))
    # ties: re-order neighbours whose walking time is within TIE_S of the best of their group
    out: list[dict[str, Any]] = []
    while rows:
        head = rows[0]["walking_s"]
        group = [r for r in rows if head - r["walking_s"] <= TIE_S]
        group.sort(key=lambda r: (-r["strides"], -r["distance_m"]))
        out.extend(group)
        rows = [r for r in rows if r not in group]
    return out


def main(argv: list[str]) -> None:
    seconds = float(argv[0]) if argv and not argv[0].startswith("-") else 10.0
    names = list(VARIANTS)
    if "--only" in argv:
        names = argv[argv.index("--only") + 1].split(",")
    workers = int(argv[argv.index("--workers") + 1]) if "--workers" in argv else 2
    extra = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    # seeds 1-3 are the ranking's set; "--seeds 4,5,6" the second set that checks it (biped4)
    seeds = [int(x) for x in argv[argv.index("--seeds") + 1].split(",")] if "--seeds" in argv else [1, 2, 3]
    jobs = [(n, seed, seconds, extra) for n in names for seed in seeds]
    runs = []
    with ProcessPoolExecutor(workers, initializer=_nice) as pool:
        for run in pool.map(_one, jobs):
            print(json.dumps(run), flush=True)
            runs.append(run)
    print(json.dumps({"ranking": rank(runs)}))


if __name__ == "__main__":
    main(sys.argv[1:])
