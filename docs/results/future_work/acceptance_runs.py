"""Acceptance runs of issue 15 items 1 and 2 (measured, no tuning): 40 s on each terrain.

Item 1: configs/sim_<terrain>.yaml (force-sensing knee ID-CLF-QP, ankle set-point PD) with the
optimised gait (gait=optimized_subject1). Item 2: configs/sim_knee_ankle_<terrain>.yaml as they
are. Both with scheduler.realtime=false, dashboard and recording off. Prints one JSON object:
per run the steps (both legs, the loop's count, as cadence counts; and the prosthesis
step cycles in the record), falls, safety actions by kind, and for the
knee-ankle runs the heel-strike / flat-foot / toe-roll durations per stance from the record.

    .venv/bin/python docs/results/future_work/acceptance_runs.py > docs/results/future_work/acceptance.json

``--knee-ankle`` runs item 2 only. ``--multicontact [row ...]`` runs
the multi-contact optimised gait against its baselines (MULTICONTACT_ROWS; default the three
subject-1 rows; docs/decisions/gaitopt.md). ``multicontact_exact*`` rows walk the piecewise-stance
files (optimized_subjectN_exact_multicontact: one piece per stance sub-domain, gaitopt.md "exact stance
curves"); every multicontact row also scores the knee against the optimum
(``knee_rmse_vs_optimum_rad``: the exact file's stance curve, the optimum's swing points). Safety actions include ``torque_saturated`` (a QP at its
own torque box; the flag fires on the solver's 1e-10 overshoot of the bound).
"""

from __future__ import annotations

import json
import os
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from framework.config.loader import load_config
from framework.gait import load_gait
from framework.signals import Domain
from framework.trial.executors import REPORTED_KINDS, _read_all
from framework.trial.scoring import falls_in, min_run_ticks, score_arrays, step_cycles

ROOT = Path(__file__).resolve().parents[3]
TERRAINS = ("rubber_floor", "track", "grass", "sidewalk")
DURATION_S = 40.0
SUB_DOMAINS = {1: "heel_strike", 2: "flat_foot", 3: "toe_roll"}


def contact_durations(ticks: np.ndarray) -> dict[str, Any]:
    """Seconds in each contact sub-domain: per stance (domain 0 span of a step cycle) and
    per run (one uninterrupted stretch of the sub-domain)."""
    t = np.asarray(ticks["t_s"], dtype=np.float64)
    dt = float(np.median(np.diff(t)))
    cd = np.asarray(ticks["contact_domain"]).astype(np.int64)
    cycles = step_cycles(ticks["domain"], min_run_ticks(t))
    per: dict[str, list[float]] = {name: [] for name in SUB_DOMAINS.values()}
    for c in cycles:
        stance = cd[c.start:c.swing_start]
        for value, name in SUB_DOMAINS.items():
            per[name].append(float(np.count_nonzero(stance == value)) * dt)
    edges = np.flatnonzero(np.diff(cd)) + 1
    starts, ends = np.r_[0, edges], np.r_[edges, cd.size]
    # every estimator stance (scuffs included): its sub-domain sequence, which must be a
    # forward heel -> flat -> toe order with each sub-domain at most once (no re-entry).
    # Stance ticks with no sub-domain are the fallback pair's (a QP failure): counted, skipped.
    stance = np.asarray(ticks["domain"]) == 0
    sequences: Counter[str] = Counter()
    s_edges = np.flatnonzero(np.diff(stance.astype(np.int8))) + 1
    for b, e in zip(np.r_[0, s_edges], np.r_[s_edges, stance.size], strict=True):
        if stance[b]:
            qp = [int(v) for v in cd[b:e] if v != 0]
            seq = [v for i, v in enumerate(qp) if i == 0 or v != qp[i - 1]]
            sequences["".join(map(str, seq))] += 1
    out: dict[str, Any] = {"stances": len(cycles), "stance_sequences": dict(sequences.most_common()),
                           "stances_not_forward": sum(n for k, n in sequences.items()
                                                      if list(k) != sorted(set(k))),
                           "stance_ticks_without_sub_domain": int(np.count_nonzero(stance & (cd == 0)))}
    for value, name in SUB_DOMAINS.items():
        arr = np.array(per[name])
        runs = np.array([(e - b) * dt for b, e in zip(starts, ends, strict=True) if cd[b] == value])
        out[name] = {
            "per_stance": ({"mean_s": round(float(arr.mean()), 4), "std_s": round(float(arr.std()), 4),
                            "min_s": round(float(arr.min()), 4), "max_s": round(float(arr.max()), 4),
                            "stances_with": int(np.count_nonzero(arr > 0))} if arr.size else None),
            "runs": int(runs.size),
            "run_median_s": round(float(np.median(runs)), 4) if runs.size else None,
            "total_s": round(float(runs.sum()), 3)}
    return out


def optimum_knee(subject: str) -> tuple[Any, np.ndarray, np.ndarray]:
    """The multicontact optimum's knee reference of ``subject``: the committed file's stance curve
    (one piece per sub-domain, within its report's fit error of the optimum) and the optimum's
    swing points over time-phase."""
    f = ROOT / "configs" / "gaits" / f"optimized_{subject}_exact_multicontact.yaml"
    report = json.loads(f.with_suffix(".report.json").read_text())
    traj = report["trajectory"]
    knee = traj["coordinates"].index("prosthesis_knee")
    swing = np.asarray(traj["domains"]["hs"]["q"], dtype=np.float64)[knee]
    return load_gait(f).curve(Domain.STANCE, "knee"), np.linspace(0.0, 1.0, swing.size), swing


def rmse_vs_optimum(ticks: np.ndarray, subject: str) -> dict[str, float | None]:
    stance_curve, tau_sw, q_sw = optimum_knee(subject)
    tau, dom = np.asarray(ticks["phase"], dtype=np.float64), np.asarray(ticks["domain"])
    ref = np.where(dom == int(Domain.STANCE), stance_curve.values(tau), np.interp(tau, tau_sw, q_sw))
    score = score_arrays(ticks["t_s"], dom, ticks["joint_pos_rad"][:, 0], ref, n_cycles=1 << 30)
    return {"stance": float(score.stance_rmse_rad), "swing": float(score.swing_rmse_rad)}


def simulate(config: Any) -> tuple[np.ndarray, list[dict[str, Any]], dict[str, Any], dict[str, Any]]:
    """framework.trial.executors.simulate, also returning the knee QP's barrier counters (empty
    without its position_barrier): what the barrier did per tick."""
    from framework.loop import ControlLoop

    loop = ControlLoop.from_config(config)
    try:
        summary = loop.run()
        ticks, events = _read_all(config.telemetry.name)
        knee = loop.manager.slots["knee"].active
        counters: dict[str, Any] = {}
        if getattr(knee, "barrier", None) is not None:
            n = knee.barrier_ticks
            counters = {"ticks": n, "active": knee.barrier_active, "relaxed": knee.barrier_relaxed,
                        "active_share": round(knee.barrier_active / n, 5) if n else None,
                        "relaxed_share": round(knee.barrier_relaxed / n, 5) if n else None,
                        "daqp_reduction_retries": knee.barrier_retries, "window_retries": knee.window_retries}
    finally:
        loop.close()
    return ticks, events, summary, counters


def run(config_file: str, overrides: list[str], knee_ankle: bool, optimum_of: str = "") -> dict[str, Any]:
    name = f"acc{os.getpid()}_{Path(config_file).stem}"
    config = load_config(ROOT / "configs" / config_file, [
        *overrides, f"duration_s={DURATION_S}", "scheduler.realtime=false", "dashboard.enabled=false",
        "recording.enabled=false", f"telemetry.name={name}", "telemetry.capacity=16384"])
    ticks, events, summary, barrier = simulate(config)
    t = np.asarray(ticks["t_s"], dtype=np.float64)
    kinds = Counter(str(e.get("kind", "")) for e in events)
    result: dict[str, Any] = {
        "config": config_file, "overrides": overrides, "sim_s": round(float(t[-1] - t[0]), 2),
        "steps": summary.get("walking", {}).get("steps"),
        "step_cycles": len(step_cycles(ticks["domain"], min_run_ticks(t))), "falls": falls_in(summary),
        "knee_rmse_rad": summary.get("walking", {}).get("knee_rmse_rad"),
        "stop_reason": str(summary.get("stop_reason", "")),
        "safety_actions": {k: n for k, n in sorted(kinds.items()) if k in REPORTED_KINDS},
        "events_by_kind": dict(sorted(kinds.items())),
    }
    if barrier:
        result["knee_barrier"] = barrier
    if optimum_of:
        result["knee_rmse_vs_optimum_rad"] = rmse_vs_optimum(ticks, optimum_of)
    if knee_ankle:
        result["contact_domains"] = contact_durations(ticks)
    return result


#: the flat-foot optimised gait has no loading response, so the default ankle law refuses it:
#: its rows run the previous ankle (configs/protocols/future_work.yaml says why)
PREVIOUS_ANKLE = ["controllers.ankle.params.stance_law=bandwidth", "controllers.ankle.params.swing_setpoint=gait",
                  "controllers.ankle.params.ground_bound=false", "controllers.ankle.fallback.params.stance_law=bandwidth",
                  "controllers.ankle.fallback.params.swing_setpoint=gait",
                  "controllers.ankle.fallback.params.ground_bound=false"]


BARRIER = "controllers.knee.params.position_barrier=true"

#: the multi-contact optimised gait (gaitopt.md "Multi-contact gait") has a loading response, so
#: its rows run main's default ankle law; the baselines beside it: the committed two-domain
#: optimum (previous ankle law, as its rows above) and the normative gait (default law)
MULTICONTACT_ROWS = {"multicontact": ["gait=optimized_subject1_multicontact"],
                     "two_domain": ["gait=optimized_subject1", *PREVIOUS_ANKLE],
                     "normative": [],
                     # subject 2 (not in the default set: name the rows to run them)
                     "multicontact_subject2": ["subject=subject2", "gait=optimized_subject2_multicontact"],
                     "two_domain_subject2": ["subject=subject2", "gait=optimized_subject2", *PREVIOUS_ANKLE],
                     "normative_subject2": ["subject=subject2"],
                     # the same optimum, stance in one piece per sub-domain (gaitopt.md "exact stance curves")
                     "multicontact_exact": ["gait=optimized_subject1_exact_multicontact"],
                     "multicontact_exact_subject2": ["subject=subject2", "gait=optimized_subject2_exact_multicontact"],
                     # the knee QP's soft-range barrier (docs/decisions/control.md, "Soft-range barrier
                     # on the knee QP"; its criterion written before these rows ran)
                     "multicontact_barrier": ["gait=optimized_subject1_multicontact", BARRIER],
                     "multicontact_barrier_subject2": ["subject=subject2", "gait=optimized_subject2_multicontact",
                                                       BARRIER],
                     "normative_barrier": [BARRIER],
                     "normative_barrier_subject2": ["subject=subject2", BARRIER],
                     # seeds 2 and 3, barrier off and on (information only)
                     **{f"multicontact{b}_seed{s}{sub}": [*(["subject=subject2"] if sub else []),
                                                          f"gait=optimized_subject{2 if sub else 1}_multicontact",
                                                          f"sim.seed={s}", *([BARRIER] if b else [])]
                        for b in ("", "_barrier") for s in (2, 3) for sub in ("", "_subject2")}}
DEFAULT_MULTICONTACT_ROWS = ["multicontact", "two_domain", "normative"]


def main_multicontact(rows: list[str]) -> None:
    out: dict[str, Any] = {"duration_s": DURATION_S, "rows": {r: [] for r in rows}}
    for terrain in TERRAINS:
        for row in rows:
            optimum_of = ("subject2" if row.endswith("subject2") else "subject1") if row.startswith("multicontact") else ""
            out["rows"][row].append(run(f"sim_{terrain}.yaml", MULTICONTACT_ROWS[row], False, optimum_of))
            print(terrain, row, "done", file=sys.stderr)
    print(json.dumps(out, indent=2))


def main() -> None:
    if "--multicontact" in sys.argv[1:]:
        # --multicontact [row ...]: rows of MULTICONTACT_ROWS (default: all three)
        rows = [a for a in sys.argv[1:] if a in MULTICONTACT_ROWS] or DEFAULT_MULTICONTACT_ROWS
        main_multicontact(rows)
        return
    only_knee_ankle = "--knee-ankle" in sys.argv[1:]
    out: dict[str, Any] = {"duration_s": DURATION_S, "optimised_gait": [], "knee_ankle": []}
    for terrain in TERRAINS:
        if not only_knee_ankle:
            out["optimised_gait"].append(run(f"sim_{terrain}.yaml", ["gait=optimized_subject1", *PREVIOUS_ANKLE], False))
            print(terrain, "gait done", file=sys.stderr)
        out["knee_ankle"].append(run(f"sim_knee_ankle_{terrain}.yaml", [], True))
        print(terrain, "knee-ankle done", file=sys.stderr)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
