"""The report of one trial: a self-contained HTML page (figures embedded) and
the same figures as PNG files, in ``<trial>/report/``.

Figures (the paper's, for one trial): knee tracking mean vs desired over tau,
knee torque mean +-3 std per domain, knee phase portrait, V and Vdot against
the bound, plus the insole CoP path and the loop timing. The RMSE table uses
:func:`framework.trial.scoring.score_ticks`, the same scoring as the evaluation.
"""

from __future__ import annotations

import base64
import html
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only: never open a window, never need a display

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from framework.telemetry.record import STAGES
from framework.trial.mcap_io import RecordData, read_record
from framework.trial.model import REPORT_DIR, TrialInfo, load_trial_info
from framework.trial.scoring import (
    STANCE,
    SWING,
    StepCycle,
    TrackingScore,
    cycle_profiles,
    score_ticks,
    scored_cycles,
)

log = logging.getLogger(__name__)
DOMAIN_NAMES = {STANCE: "stance", SWING: "swing (non-stance)"}
FIGURES = ("knee_tracking", "knee_torque", "phase_portrait", "clf", "cop_path", "loop_timing")


class ReportError(Exception):
    """The trial cannot be reported (no record, no ticks)."""


def _no_data(ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")


def fig_knee_tracking(ticks: np.ndarray, cycles: list[StepCycle]) -> Figure:
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    actual = cycle_profiles(ticks, ticks["joint_pos_rad"][:, 0], cycles)
    desired = cycle_profiles(ticks, ticks["desired_rad"][:, 0], cycles)
    for ax, domain in zip(axes, (STANCE, SWING), strict=True):
        a, d = actual[domain], desired[domain]
        if a.cycles == 0:
            _no_data(ax, "no step cycles")
        else:
            ax.fill_between(a.tau, a.mean - a.std, a.mean + a.std, alpha=0.25, color="C0")
            ax.plot(a.tau, a.mean, color="C0", label=f"actual (mean of {a.cycles})")
            ax.plot(d.tau, d.mean, "k--", label="desired")
        ax.set_title(DOMAIN_NAMES[domain])
        ax.set_xlabel("phase tau")
    axes[0].set_ylabel("knee angle [rad]")
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle("Knee tracking over scored step cycles")
    fig.tight_layout()
    return fig


def fig_knee_torque(ticks: np.ndarray, cycles: list[StepCycle]) -> Figure:
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    torque = cycle_profiles(ticks, ticks["torque_cmd_nm"][:, 0], cycles)
    for ax, domain in zip(axes, (STANCE, SWING), strict=True):
        p = torque[domain]
        if p.cycles == 0:
            _no_data(ax, "no step cycles")
        else:
            ax.fill_between(p.tau, p.mean - 3 * p.std, p.mean + 3 * p.std, alpha=0.25, color="C3",
                            label="mean +- 3 std")
            ax.plot(p.tau, p.mean, color="C3", label=f"mean of {p.cycles}")
        ax.set_title(DOMAIN_NAMES[domain])
        ax.set_xlabel("phase tau")
    axes[0].set_ylabel("knee torque [N m]")
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle("Knee control input")
    fig.tight_layout()
    return fig


def fig_phase_portrait(ticks: np.ndarray, cycles: list[StepCycle]) -> Figure:
    fig, ax = plt.subplots(figsize=(5, 4))
    span = slice(cycles[0].start, cycles[-1].end) if cycles else slice(None)
    q, qd = ticks["joint_pos_rad"][span, 0], ticks["joint_vel_rad_s"][span, 0]
    if len(q) == 0:
        _no_data(ax, "no ticks")
    else:
        ax.plot(q, qd, lw=0.7)
    ax.set_xlabel("knee angle [rad]")
    ax.set_ylabel("knee velocity [rad/s]")
    ax.set_title(f"Knee phase portrait ({len(cycles)} step cycles)" if cycles else "Knee phase portrait")
    fig.tight_layout()
    return fig


def fig_clf(ticks: np.ndarray, cycles: list[StepCycle]) -> Figure:
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    span = slice(cycles[0].start, cycles[min(3, len(cycles) - 1)].end) if cycles else slice(None)
    t = ticks["t_s"][span]
    v, vdot, bound = (ticks[name][span] for name in ("clf_v", "clf_vdot", "clf_bound"))
    if not np.isfinite(vdot).any():
        _no_data(top, "no CLF in this trial (controller without a CLF)")
    else:
        top.plot(t, vdot, lw=0.8, label="dV/dt")
        top.plot(t, bound, lw=0.8, label="bound -gamma/eps V")
        top.legend(loc="best", fontsize=8)
        bottom.plot(t, v, color="C2", lw=0.8)
    top.set_ylabel("dV/dt, bound")
    bottom.set_ylabel("V")
    bottom.set_xlabel("time [s]")
    top.set_title("CLF derivative against its bound (first 4 scored steps)")
    fig.tight_layout()
    return fig


def fig_cop_path(ticks: np.ndarray, cycles: list[StepCycle]) -> Figure:
    fig, (path, force) = plt.subplots(1, 2, figsize=(9, 3.6))
    loaded = np.isfinite(ticks["insole_fz_n"]) & (ticks["insole_fz_n"] > 20.0)
    cop = ticks["insole_cop_m"][loaded]
    if len(cop) == 0:
        _no_data(path, "no insole load")
    else:
        sc = path.scatter(cop[:, 0], cop[:, 1], c=ticks["phase"][loaded], s=3, cmap="viridis")
        fig.colorbar(sc, ax=path, label="tau")
    path.set_xlabel("CoP x (forward of ankle) [m]")
    path.set_ylabel("CoP y [m]")
    path.set_title("Insole centre of pressure path")
    force.plot(ticks["t_s"], ticks["insole_fz_n"], lw=0.6)
    force.set_xlabel("time [s]")
    force.set_ylabel("insole Fz [N]")
    fig.tight_layout()
    return fig


def fig_loop_timing(ticks: np.ndarray, cycles: list[StepCycle]) -> Figure:
    fig, (hist, late) = plt.subplots(1, 2, figsize=(9, 3.4))
    stages = ticks["stage_us"].astype(np.float64)
    hist.boxplot([stages[:, i] for i in range(stages.shape[1])], showfliers=False)
    hist.set_xticks(range(1, len(STAGES) + 1), STAGES, rotation=30)
    hist.set_ylabel("stage time [us]")
    hist.set_title("Per-tick stage time")
    late.plot(ticks["t_s"], ticks["lateness_us"], lw=0.5)
    late.set_xlabel("time [s]")
    late.set_ylabel("tick lateness [us]")
    late.set_title(f"Lateness (overruns: {int(ticks['overruns'][-1]) if len(ticks) else 0})")
    fig.tight_layout()
    return fig


_FIGURE_FUNCS: dict[str, Callable[[np.ndarray, list[StepCycle]], Figure]] = {
    "knee_tracking": fig_knee_tracking, "knee_torque": fig_knee_torque,
    "phase_portrait": fig_phase_portrait, "clf": fig_clf, "cop_path": fig_cop_path,
    "loop_timing": fig_loop_timing,
}


def _fmt(value: float, digits: int = 4) -> str:
    return "n/a" if not np.isfinite(value) else f"{value:.{digits}f}"


def _rmse_table(score: TrackingScore) -> str:
    def cell(name: str, value: float) -> str:
        return f'<td class="rmse" id="{name}" data-value="{value!r}">{_fmt(value)}</td>'

    return ("<table><tr><th></th><th>Stance RMSE [rad]</th><th>Swing RMSE [rad]</th>"
            "<th>cycles scored</th><th>steps</th></tr>"
            f"<tr><th>knee</th>{cell('stance_rmse_rad', score.stance_rmse_rad)}"
            f"{cell('swing_rmse_rad', score.swing_rmse_rad)}"
            f"<td>{score.cycles_scored} (after {score.warmup_cycles} warm-up)</td>"
            f"<td>{score.steps}</td></tr></table>")


def _info_table(info: TrialInfo, data: RecordData) -> str:
    rows = [("trial", info.trial_id), ("subject", info.subject), ("device", info.device),
            ("terrain / site", info.terrain), ("HAL", info.hal_mode),
            ("controllers", ", ".join(f"{k}: {v}" for k, v in info.controllers.items())),
            ("operator", info.operator), ("start", info.start_utc),
            ("stop", info.stop_utc or "not finished (recorder killed?)"),
            ("ticks", str(len(data.ticks))), ("lost ticks", str(info.loss.ticks_lost)),
            ("record complete", "yes" if data.complete else f"no: {data.error}"),
            ("config hash", info.config_hash[:16]), ("version", info.project_version)]
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in rows)
    return f"<table>{body}</table>"


def _events_table(events: list[dict[str, Any]], limit: int = 200) -> str:
    if not events:
        return "<p>No events.</p>"
    body = "".join(f"<tr><td>{e['t']:.3f}</td><td>{html.escape(str(e['kind']))}</td>"
                   f"<td>{html.escape(str(e['source']))}</td><td>{html.escape(str(e['detail']))}</td></tr>"
                   for e in events[:limit])
    more = f"<p>{len(events) - limit} more events not shown.</p>" if len(events) > limit else ""
    return f"<table><tr><th>t [s]</th><th>kind</th><th>source</th><th>detail</th></tr>{body}</table>{more}"


_STYLE = ("body{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}"
          "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;"
          "text-align:left}img{max-width:100%}h2{border-bottom:1px solid #ddd}")


def render_figures(ticks: np.ndarray, cycles: list[StepCycle], out_dir: Path) -> dict[str, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, make in _FIGURE_FUNCS.items():
        fig = make(ticks, cycles)
        path = out_dir / f"{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths[name] = path
    return paths


def write_report(trial_dir: Path, warmup_cycles: int = 2, n_cycles: int = 11) -> Path:
    """Write ``report/index.html`` and ``report/<figure>.png``; returns the HTML path."""
    info = load_trial_info(trial_dir)
    data = read_record(trial_dir / info.record_file)
    if len(data.ticks) == 0:
        raise ReportError(f"trial {trial_dir} has no recorded ticks")
    ticks = data.ticks
    score = score_ticks(ticks, warmup_cycles, n_cycles)
    cycles = scored_cycles(ticks, warmup_cycles, n_cycles)
    out_dir = trial_dir / REPORT_DIR
    figures = render_figures(ticks, cycles, out_dir)
    sections = []
    for name, path in figures.items():
        encoded = base64.b64encode(path.read_bytes()).decode()
        sections.append(f'<h2>{name.replace("_", " ")}</h2>'
                        f'<img id="fig-{name}" alt="{name}" src="data:image/png;base64,{encoded}">')
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>Trial {info.trial_id}</title>"
            f"<style>{_STYLE}</style></head><body><h1>Trial {html.escape(info.trial_id)}</h1>"
            f"{_info_table(info, data)}<h2>Tracking RMSE</h2>{_rmse_table(score)}"
            f"{''.join(sections)}<h2>Events</h2>{_events_table(data.events)}</body></html>")
    index = out_dir / "index.html"
    index.write_text(page)
    log.info("report of %s: %s", info.trial_id, index)
    return index
