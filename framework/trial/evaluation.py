"""The evaluation: a protocol's trials -> ``results.json``, ``tables.md`` and
figures in the paper's layout (Table A: terrains, Table B: controllers x subjects).

``results.json`` is ``{"cells": [{"table", "terrain", "subject", "controller",
"stance_rmse_rad": {"mean", "std"}, "swing_rmse_rad": {"mean", "std"},
"steps", "falls", "seeds", "trials", "n_complete", "complete_seeds", "cycles_scored",
"epsilon", "stance_saturation_max", "safety_events"}]}`` (plus ``speed_m_s``/``gains``
only for cells of a speed or gain sweep). Mean and sample std are over the
*complete* trials (all scored cycles walked, no fall); ``steps`` is the fewest
steps any seed walked; ``falls`` the total over seeds.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
import warnings
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from tqdm import tqdm

from framework._numerics import dispatch
from framework.trial.executors import (
    EvaluationError,
    TrialOutcome,
    job_config_data,
    run_local,
    run_ray,
    trial_fingerprint,
)
from framework.trial.protocol import (
    CellKey,
    EpsilonSweep,
    Protocol,
    TableSpec,
    TrialJob,
    expand,
    load_protocol,
    sweep_jobs,
    unique_jobs,
)
from framework.trial.scoring import STANCE, SWING, TrialResult, aggregate_cell

log = logging.getLogger(__name__)
EXECUTORS = ("local", "ray")


def trial_result(outcome: TrialOutcome) -> TrialResult:
    return TrialResult(outcome.stance_rmse_rad, outcome.swing_rmse_rad, outcome.cycles_scored,
                       outcome.falls, outcome.steps, outcome.job.seed, outcome.error)


def _worst(values: list[float]) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return max(finite) if finite else None


def cell_result(key: CellKey, outcomes: list[TrialOutcome], scored_cycles: int) -> dict[str, Any]:
    cell: dict[str, Any] = {
        "table": key.table, "terrain": key.terrain, "subject": key.subject,
        "controller": key.controller,
        **aggregate_cell([trial_result(o) for o in outcomes], scored_cycles),
        "epsilon": outcomes[0].epsilon if outcomes else None,
        "stance_saturation_max": _worst([o.stance_saturation for o in outcomes]),
        "safety_events": sum(o.safety_events for o in outcomes),
    }
    if key.variant:
        cell["variant"] = key.variant
    if key.speed_m_s is not None:
        cell["speed_m_s"] = key.speed_m_s
    if key.gains:
        cell["gains"] = dict(key.gains)
    errors = [f"seed {o.job.seed}: {o.error}" for o in outcomes if o.error]
    if errors:
        cell["errors"] = errors
    return cell


def _fmt(cell: dict[str, Any], part: str) -> str:
    """``mean ± std``; ``(k/n)`` when the cell rests on fewer complete trials than seeds."""
    stat = cell[part]
    mean, std = stat["mean"], stat["std"]
    short = cell["n_complete"] < cell["trials"]
    if mean is None:
        return f"n/a ({cell['n_complete']}/{cell['trials']})"
    text = f"{mean:.4f} ± {std or 0.0:.4f}"
    return f"{text} ({cell['n_complete']}/{cell['trials']})" if short else text


def _value(cell: dict[str, Any], table: TableSpec, dim: str) -> str:
    return str(cell[dim])


def table_markdown(protocol: Protocol, table: TableSpec, cells: list[dict[str, Any]], variant: str = "") -> str:
    """One table in the paper's layout: rows x (stance | swing) x columns."""
    rows = getattr(table, f"{table.rows}s")
    cols = getattr(table, f"{table.columns}s")
    mine = [c for c in cells if c["table"] == table.name and "speed_m_s" not in c and "gains" not in c
            and c.get("variant", "") == variant]
    index = {(_value(c, table, table.rows), _value(c, table, table.columns)): c for c in mine}
    head = [""] + [f"Stance {protocol.label(c)}" for c in cols] + [f"Swing {protocol.label(c)}" for c in cols]
    title = (table.title or table.name) + (f" (variant {variant})" if variant else "")
    lines = [f"### {title}", "",
             "Knee tracking RMSE (rad), mean ± std over the complete trials of seeds "
             + str(protocol.seeds) + " (k/n: only k of n trials complete)", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        stance = [_fmt(index[(r, c)], "stance_rmse_rad") if (r, c) in index else "" for c in cols]
        swing = [_fmt(index[(r, c)], "swing_rmse_rad") if (r, c) in index else "" for c in cols]
        lines.append("| " + " | ".join([protocol.label(r), *stance, *swing]) + " |")
    lines += ["", table_footer(protocol, mine), ""]
    return "\n".join(lines)


def table_footer(protocol: Protocol, cells: list[dict[str, Any]]) -> str:
    """Counts under a table: trials, complete trials, scored cycles, falls, and every cell
    that rests on fewer complete trials than seeds (its RMSE is over those only)."""
    trials = sum(c["trials"] for c in cells)
    complete = sum(c["n_complete"] for c in cells)
    falls = sum(c["falls"] for c in cells)
    cycles = sum(c["cycles_scored"] for c in cells)
    eps = sorted({c["epsilon"] for c in cells if c.get("epsilon") is not None})
    text = (f"Trials: {trials}; complete (all {protocol.trial.scored_cycles} scored cycles, no fall): "
            f"{complete}; scored cycles: {cycles}; falls: {falls}; fewest steps in a trial: "
            f"{min((c['steps'] for c in cells), default=0)}"
            + (f"; epsilon {', '.join(f'{e:g}' for e in eps)}" if eps else "") + ". "
            "RMSE is over complete trials only.")
    short = [c for c in cells if c["n_complete"] < c["trials"]]
    if short:
        text += " Cells on fewer complete trials than seeds: " + "; ".join(
            f"{protocol.label(c['controller'])} / {protocol.label(c['terrain'])} / "
            f"{protocol.label(c['subject'])}: {c['n_complete']} of {c['trials']} "
            f"({c['falls']} falls)" for c in short) + "."
    return text


def _series_profile(outcomes: list[TrialOutcome], domain: int, signal: str) -> tuple[np.ndarray, np.ndarray]:
    rows = [o.profiles[domain][signal] for o in outcomes if o.profiles and len(o.profiles[domain][signal])]
    if not rows:
        return np.full(101, np.nan), np.full(101, np.nan)
    stack = np.vstack(rows)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(stack, axis=0), np.nanstd(stack, axis=0)


def table_figure(protocol: Protocol, table: TableSpec, by_cell: dict[CellKey, list[TrialOutcome]],
                 path: Path) -> Path:
    """Torque mean +-3 std and knee tracking (mean vs desired) over tau, stance then swing."""
    rows = getattr(table, f"{table.rows}s")
    cols = getattr(table, f"{table.columns}s")
    fig, axes = plt.subplots(len(rows), 2, figsize=(10, 2.6 * len(rows)), squeeze=False)
    x = np.concatenate([np.linspace(0, 1, 101), 1 + np.linspace(0, 1, 101)])
    for i, r in enumerate(rows):
        torque_ax, track_ax = axes[i]
        first_desired: np.ndarray | None = None
        for j, c in enumerate(cols):
            outcomes = [o for k, v in by_cell.items() if k.table == table.name and not k.gains and not k.variant
                        and k.speed_m_s is None and getattr(k, table.rows) == r
                        and getattr(k, table.columns) == c for o in v]
            if not outcomes:
                continue
            color = f"C{j}"
            parts = [_series_profile(outcomes, d, "torque") for d in (STANCE, SWING)]
            mean = np.concatenate([p[0] for p in parts])
            std = np.concatenate([p[1] for p in parts])
            torque_ax.fill_between(x, mean - 3 * std, mean + 3 * std, color=color, alpha=0.2)
            torque_ax.plot(x, mean, color=color, label=protocol.label(c))
            knee = np.concatenate([_series_profile(outcomes, d, "knee")[0] for d in (STANCE, SWING)])
            track_ax.plot(x, knee, color=color, label=protocol.label(c))
            desired = np.concatenate([_series_profile(outcomes, d, "desired")[0] for d in (STANCE, SWING)])
            if first_desired is None:
                track_ax.plot(x, desired, "k--", lw=1, label="desired")
                first_desired = desired
            elif not np.allclose(desired, first_desired, atol=1e-3, equal_nan=True):
                # a row with its own gait (protocol `gait:`) tracks its own desired curve
                track_ax.plot(x, desired, "--", color=color, lw=1, label=f"desired ({protocol.label(c)})")
        for ax in (torque_ax, track_ax):
            ax.axvline(1.0, color="0.7", lw=0.8)
            ax.set_xlabel("stance tau  |  swing tau")
        torque_ax.set_ylabel(f"{protocol.label(r)}\nknee torque [N m]")
        track_ax.set_ylabel("knee [rad]")
    axes[0][0].set_title("control input: mean ± 3 std")
    axes[0][1].set_title("output tracking: mean")
    axes[0][1].legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _run_jobs(protocol: Protocol, jobs: list[TrialJob], out: Path, workers: int, executor: str,
              address: str | None, progress: bool, what: str,
              done: dict[str, TrialOutcome] | None = None) -> tuple[list[TrialOutcome], list[TrialOutcome]]:
    """Outcomes of ``jobs`` (in order) and the trials that actually ran. A job whose full
    trial key (:func:`trial_fingerprint`) matches another job's, or a trial in ``done``
    (fingerprint -> outcome), takes that outcome (under its own key) instead of running again."""
    for job in jobs:  # a bad reference fails here, before any trial runs
        job_config_data(protocol, job, "check")
    prints = [trial_fingerprint(protocol, job) for job in jobs]
    known = dict(done or {})
    todo: dict[str, TrialJob] = {}
    for job, fp in zip(jobs, prints, strict=True):
        if fp not in known:
            todo.setdefault(fp, job)
    ran: list[TrialOutcome] = []
    if todo:
        bar = tqdm(total=len(todo), desc=f"{protocol.name} {what} ({executor}, {workers} workers)",
                   unit="trial", disable=not progress)

        def on_done(outcome: TrialOutcome) -> None:
            bar.set_postfix_str(outcome.key[:40])
            bar.update(1)

        try:
            if executor == "local":
                ran = run_local(protocol, list(todo.values()), str(out), workers, on_done)
            else:
                ran = run_ray(protocol, list(todo.values()), str(out), workers, address, on_done)
        finally:
            bar.close()
        by_key = {o.key: o for o in ran}
        known.update({fp: by_key[job.key] for fp, job in todo.items()})
    outcomes = []
    for job, fp in zip(jobs, prints, strict=True):
        twin = known[fp]
        outcomes.append(twin if twin.key == job.key else dataclasses.replace(twin, key=job.key, job=job))
    return outcomes, ran


def scaling(outcomes: list[TrialOutcome]) -> dict[str, Any]:
    """Cost per trial of the trials that ran: wall and CPU seconds per simulated second
    (p50 / max over trials), and the totals (issue 13 target 6: how the protocol grows)."""
    ok = [o for o in outcomes if o.sim_s > 0.0]
    if not ok:
        return {"trials": 0}
    wall = np.array([o.wall_s / o.sim_s for o in ok])
    cpu = np.array([o.cpu_s / o.sim_s for o in ok])
    return {"trials": len(ok), "sim_s_total": round(sum(o.sim_s for o in ok), 1),
            "cpu_s_total": round(sum(o.cpu_s for o in ok), 1),
            "wall_s_per_sim_s": {"p50": round(float(np.median(wall)), 4), "max": round(float(wall.max()), 4)},
            "cpu_s_per_sim_s": {"p50": round(float(np.median(cpu)), 4), "max": round(float(cpu.max()), 4)}}


def choose_epsilon(sweep: EpsilonSweep, cells: list[dict[str, Any]]) -> dict[str, Any]:
    """Apply the protocol's criterion to the sweep's cells (one per epsilon x controller).

    Returns ``{"epsilon", "criterion_met", "per_epsilon": [{"epsilon", "eligible", "reasons"}]}``.
    Only completion and torque saturation enter; tracking RMSE does not."""
    per: list[dict[str, Any]] = []
    for eps in sweep.values:
        mine = [c for c in cells if c["epsilon"] == eps]
        reasons = []
        for c in mine:
            if sweep.require_complete and c["n_complete"] < c["trials"]:
                reasons.append(f"{c['controller']}: {c['n_complete']} of {c['trials']} trials complete "
                               f"({c['falls']} falls)")
            sat = c.get("stance_saturation_max")
            if sat is None or not math.isfinite(sat):
                reasons.append(f"{c['controller']}: no scored stance ticks")
            elif sat > sweep.max_stance_saturation:
                reasons.append(f"{c['controller']}: knee torque at its limit in {100 * sat:.2f} % of stance "
                               f"ticks (limit {100 * sweep.max_stance_saturation:g} %)")
        per.append({"epsilon": eps, "eligible": not reasons and bool(mine), "reasons": reasons})
    eligible = [p["epsilon"] for p in per if p["eligible"]]
    chosen = min(eligible) if eligible else max(sweep.values)
    return {"epsilon": chosen, "criterion_met": bool(eligible), "per_epsilon": per}


def sweep_markdown(protocol: Protocol, sweep: EpsilonSweep, cells: list[dict[str, Any]],
                   choice: dict[str, Any]) -> str:
    eps = sweep.values
    head = ["epsilon"] + [f"{e:g}" for e in eps]
    lines = [f"### Epsilon sweep ({protocol.label(sweep.terrain)}, {protocol.label(sweep.subject)})", "",
             "Knee tracking RMSE (rad) stance / swing over complete trials (k/n when fewer than seeds), "
             "and the largest share of scored stance ticks with the knee torque at its limit.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    index = {(c["controller"], c["epsilon"]): c for c in cells}
    for ctrl in sweep.controllers:
        row = [protocol.label(ctrl)]
        for e in eps:
            c = index.get((ctrl, e))
            if c is None:
                row.append("")
                continue
            sat = c.get("stance_saturation_max")
            sat_text = "n/a" if sat is None else f"{100 * sat:.1f} %"
            row.append(f"{_fmt(c, 'stance_rmse_rad')} / {_fmt(c, 'swing_rmse_rad')}; sat {sat_text}")
        lines.append("| " + " | ".join(row) + " |")
    why = "; ".join(f"{p['epsilon']:g}: " + ("eligible" if p["eligible"] else ", ".join(p["reasons"]))
                    for p in choice["per_epsilon"])
    met = "" if choice["criterion_met"] else " No value met the criterion: the softest is used."
    lines += ["", f"Headline epsilon by the protocol's criterion (stiffest value with every trial "
              f"complete{'' if sweep.require_complete else ' (not required)'} and at most "
              f"{100 * sweep.max_stance_saturation:g} % of stance ticks at the torque limit): "
              f"**{choice['epsilon']:g}**.{met} Per value: {why}.", ""]
    return "\n".join(lines)


def sweep_figure(protocol: Protocol, sweep: EpsilonSweep, cells: list[dict[str, Any]], chosen: float,
                 path: Path) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), squeeze=False)
    for ax, part, title in ((axes[0][0], "stance_rmse_rad", "stance"), (axes[0][1], "swing_rmse_rad", "swing")):
        for j, ctrl in enumerate(sweep.controllers):
            pts = sorted((c["epsilon"], c[part]["mean"], c[part]["std"] or 0.0, c["n_complete"], c["trials"])
                         for c in cells if c["controller"] == ctrl and c[part]["mean"] is not None)
            if not pts:
                continue
            x, y, e = (np.array([p[i] for p in pts]) for i in range(3))
            ax.errorbar(x, y, yerr=e, color=f"C{j}", marker="o", capsize=3, label=protocol.label(ctrl))
            for xi, yi, k, n in ((p[0], p[1], p[3], p[4]) for p in pts):
                if k < n:
                    ax.annotate(f"{k}/{n}", (xi, yi), fontsize=7, textcoords="offset points", xytext=(3, 3))
        ax.axvline(chosen, color="0.5", ls="--", lw=1)
        ax.set_xscale("log")
        ax.minorticks_off()  # log minor labels overlap the swept values
        ax.set_xticks(sweep.values, [f"{v:g}" for v in sweep.values])
        ax.set_xlabel("epsilon (smaller: stiffer output dynamics)")
        ax.set_ylabel(f"{title} knee RMSE [rad]")
    axes[0][0].legend(fontsize=7)
    axes[0][0].set_title("complete trials only; dashed: headline epsilon")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def run_evaluation(protocol_path: Path, out: Path, workers: int = 2, executor: str = "local",
                   address: str | None = None, progress: bool = True) -> Path:
    """Run every trial of the protocol and write results.json, tables.md, figures (and with
    an epsilon sweep sweep.json, its table and figure; the sweep runs first and its
    criterion sets the headline epsilon)."""
    if executor not in EXECUTORS:
        raise EvaluationError(f"unknown executor '{executor}' (choose from {', '.join(EXECUTORS)})")
    if workers < 1:
        raise EvaluationError(f"workers must be at least 1, got {workers}")
    protocol = load_protocol(protocol_path)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    scored = protocol.trial.scored_cycles
    sweep = protocol.epsilon_sweep
    sweep_outcomes: list[TrialOutcome] = []
    sweep_ran: list[TrialOutcome] = []
    sweep_md = ""
    sweep_fig: Path | None = None
    if sweep is not None:
        by_eps = sweep_jobs(protocol)
        jobs = [j for per in by_eps.values() for js in per.values() for j in js]
        expand(protocol)  # table references are checked before the sweep runs
        sweep_outcomes, sweep_ran = _run_jobs(protocol, jobs, out, workers, executor, address, progress, "sweep")
        by_key = {o.key: o for o in sweep_outcomes}
        sweep_cells = []
        for eps, per in by_eps.items():
            for ctrl, js in per.items():
                key = CellKey("sweep", sweep.terrain, sweep.subject, ctrl, None, (("epsilon", eps),))
                cell = cell_result(key, [by_key[j.key] for j in js], scored)
                cell["epsilon"] = eps
                cell.pop("gains", None)
                sweep_cells.append(cell)
        choice = choose_epsilon(sweep, sweep_cells)
        (out / "sweep.json").write_text(json.dumps({"criterion": sweep.model_dump(), "choice": choice,
                                                    "cells": sweep_cells}, indent=2))
        sweep_md = sweep_markdown(protocol, sweep, sweep_cells, choice)
        sweep_fig = sweep_figure(protocol, sweep, sweep_cells, choice["epsilon"], out / "figure_sweep.png")
        protocol = protocol.model_copy(update={"shared_gains": {**protocol.shared_gains,
                                                                "epsilon": choice["epsilon"]}})
    cells = expand(protocol)
    jobs = unique_jobs(cells)
    # Table trials with the same full trial key as a sweep trial (the headline epsilon's) take
    # its outcome; the rest run once each.
    done = {trial_fingerprint(protocol, o.job): o for o in sweep_outcomes}
    outcomes, fresh = _run_jobs(protocol, jobs, out, workers, executor, address, progress, "tables", done)
    by_key = {o.key: o for o in outcomes}
    by_cell = {key: [by_key[j.key] for j in cell_jobs] for key, cell_jobs in cells.items()}
    results = {"cells": [cell_result(key, v, scored) for key, v in by_cell.items()]}
    results_path = out / "results.json"
    results_path.write_text(json.dumps(results, indent=2))
    figures = [table_figure(protocol, t, by_cell, out / f"figure_{t.name}.png") for t in protocol.tables]
    markdown = [f"# {protocol.name}: tracking RMSE in simulation", "", protocol.description, ""]
    markdown += [table_markdown(protocol, t, results["cells"]) for t in protocol.tables]
    markdown += [table_markdown(protocol, t, results["cells"], v) for v in protocol.variants for t in protocol.tables]
    if sweep_md:
        markdown.append(sweep_md)
    markdown += [f"![{f.stem}]({f.name})" for f in [*figures, *([sweep_fig] if sweep_fig else [])]]
    (out / "tables.md").write_text("\n".join(markdown) + "\n")
    every = sorted({o.key: o for o in [*sweep_ran, *fresh]}.values(), key=lambda o: o.key)
    failed = {o.key: o.error for o in every if o.error}
    run: dict[str, Any] = {"protocol": str(protocol_path), "executor": executor, "workers": workers,
           "trials": len(every), "trials_named": len(sweep_outcomes) + len(jobs),
           "wall_s": time.perf_counter() - start, "scaling": scaling(every),
           "headline_epsilon": protocol.shared_gains.get("epsilon"),
           # which kernels the numbers came from (workers inherit this process's environment):
           # the same seeds give the same bits only on the same numerics (framework/_numerics.py)
           "numerics": dispatch(),
           "trials_detail": {o.key: {"stance_rmse_rad": o.stance_rmse_rad, "swing_rmse_rad": o.swing_rmse_rad,
                                     "cycles_scored": o.cycles_scored, "steps": o.steps, "falls": o.falls,
                                     "epsilon": o.epsilon, "stance_saturation": o.stance_saturation,
                                     "safety_events": o.safety_events,
                                     "stop_reason": o.stop_reason, "sim_s": o.sim_s, "wall_s": o.wall_s,
                                     "cpu_s": o.cpu_s, "trial_dir": o.trial_dir}
                             for o in every},
           "failed": failed}
    (out / "run.json").write_text(json.dumps(run, indent=2))
    if failed:
        log.warning("%d of %d trials failed: see %s", len(failed), len(every), out / "run.json")
    return results_path
