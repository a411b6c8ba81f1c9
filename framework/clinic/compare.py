"""Comparing trials: knee tracking and torque over phase (mean +- sd over step cycles,
per trial), RMSE bars and a table; HTML (figures embedded) and PNG files.

The scoring is the run summary's and the database's: every complete step cycle after
the two warm-up cycles. Trials are labelled with what the database shows (a blinded
trial by its code).
"""

from __future__ import annotations

import base64
import html
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only

import matplotlib.pyplot as plt
import numpy as np

from framework.clinic.db import Trial
from framework.clinic.outcome import ALL_CYCLES
from framework.trial.mcap_io import read_record
from framework.trial.model import RECORD_FILE
from framework.trial.scoring import (
    STANCE,
    SWING,
    DomainProfile,
    cycle_profiles,
    score_ticks,
    scored_cycles,
)

DOMAINS = {STANCE: "stance", SWING: "swing"}
FIGURES = ("knee_tracking", "knee_torque", "rmse")


class CompareError(Exception):
    """Trials that cannot be compared (fewer than two, a missing record)."""


@dataclass
class TrialProfiles:
    trial_id: str
    label: str
    subject: str
    date: str
    controller: str
    terrain: str
    steps: int
    falls: int
    stance_rmse_rad: float
    swing_rmse_rad: float
    cycles: int
    knee: dict[int, DomainProfile]
    desired: dict[int, DomainProfile]
    torque: dict[int, DomainProfile]

    def row(self) -> dict[str, Any]:
        out = {k: v for k, v in asdict(self).items() if k not in ("knee", "desired", "torque")}
        for key in ("stance_rmse_rad", "swing_rmse_rad"):
            out[key] = out[key] if math.isfinite(out[key]) else None
        return out


def trial_profiles(row: Trial, label: str | None = None) -> TrialProfiles:
    record = Path(row.record_path) / RECORD_FILE
    if not record.is_file():
        raise CompareError(f"trial {row.id}: no record at {record}")
    ticks = read_record(record).ticks
    if len(ticks) == 0:
        raise CompareError(f"trial {row.id}: the record holds no ticks")
    score = score_ticks(ticks, n_cycles=ALL_CYCLES)
    cycles = scored_cycles(ticks, n_cycles=ALL_CYCLES)
    controller = row.controllers.get("knee", row.knee_controller)
    return TrialProfiles(
        trial_id=row.id, label=label or f"{controller} {row.start_utc[:10]} ({row.id[-6:]})",
        subject=row.subject_id, date=row.start_utc[:10], controller=controller,
        terrain=Path(row.terrain).stem, steps=int(row.steps or 0), falls=int(row.falls or 0),
        stance_rmse_rad=score.stance_rmse_rad, swing_rmse_rad=score.swing_rmse_rad,
        cycles=score.cycles_scored,
        knee=cycle_profiles(ticks, ticks["joint_pos_rad"][:, 0], cycles),
        desired=cycle_profiles(ticks, ticks["desired_rad"][:, 0], cycles),
        torque=cycle_profiles(ticks, ticks["torque_cmd_nm"][:, 0], cycles))


def _profile_figure(trials: list[TrialProfiles], signal: str, ylabel: str, title: str) -> Any:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, domain in zip(axes, (STANCE, SWING), strict=True):
        for i, t in enumerate(trials):
            p: DomainProfile = getattr(t, signal)[domain]
            color = f"C{i % 10}"
            if p.cycles == 0:
                continue
            ax.fill_between(p.tau, p.mean - p.std, p.mean + p.std, alpha=0.2, color=color)
            ax.plot(p.tau, p.mean, color=color, label=f"{t.label} (n={p.cycles})")
            if signal == "knee":
                d = t.desired[domain]
                ax.plot(d.tau, d.mean, color=color, ls="--", lw=1)
        ax.set_title(DOMAINS[domain])
        ax.set_xlabel("phase tau")
    axes[0].set_ylabel(ylabel)
    axes[0].legend(loc="best", fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _rmse_figure(trials: list[TrialProfiles]) -> Any:
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(trials) + 2), 3.6))
    x = np.arange(len(trials))
    stance = [t.stance_rmse_rad for t in trials]
    swing = [t.swing_rmse_rad for t in trials]
    ax.bar(x - 0.2, np.nan_to_num(stance), 0.4, label="stance", color="C0")
    ax.bar(x + 0.2, np.nan_to_num(swing), 0.4, label="swing", color="C1")
    ax.set_xticks(x, [t.label for t in trials], rotation=15, ha="right", fontsize=7)
    ax.set_ylabel("knee RMSE [rad]")
    ax.legend(fontsize=8)
    ax.set_title("Knee tracking RMSE per trial")
    fig.tight_layout()
    return fig


def _fmt(value: float | None) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:.4f}"


def _table(trials: list[TrialProfiles]) -> str:
    head = ("<tr><th>trial</th><th>subject</th><th>date</th><th>controller</th><th>terrain</th>"
            "<th>steps</th><th>falls</th><th>cycles</th><th>RMSE stance [rad]</th>"
            "<th>RMSE swing [rad]</th></tr>")
    body = "".join(
        f"<tr><td>{html.escape(t.trial_id)}</td><td>{html.escape(t.subject)}</td>"
        f"<td>{t.date}</td><td>{html.escape(t.controller)}</td><td>{html.escape(t.terrain)}</td>"
        f"<td>{t.steps}</td><td>{t.falls}</td><td>{t.cycles}</td>"
        f"<td>{_fmt(t.stance_rmse_rad)}</td><td>{_fmt(t.swing_rmse_rad)}</td></tr>"
        for t in trials)
    return f"<table id='compare-table'>{head}{body}</table>"


_STYLE = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
          "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;"
          "text-align:left}img{max-width:100%}")


def compare_trials(rows: list[Trial], out: Path) -> Path:
    """Write ``out/index.html``, ``out/<figure>.png`` and ``out/compare.json``."""
    if len(rows) < 2:
        raise CompareError(f"compare needs at least two trials, got {len(rows)}")
    trials = [trial_profiles(r) for r in rows]
    out.mkdir(parents=True, exist_ok=True)
    figures = {
        "knee_tracking": _profile_figure(trials, "knee", "knee angle [rad]",
                                         "Knee tracking (solid: mean +- sd; dashed: desired)"),
        "knee_torque": _profile_figure(trials, "torque", "knee torque [N m]",
                                       "Knee torque (mean +- sd)"),
        "rmse": _rmse_figure(trials),
    }
    sections = []
    for name, fig in figures.items():
        path = out / f"{name}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        encoded = base64.b64encode(path.read_bytes()).decode()
        sections.append(f"<h2>{name.replace('_', ' ')}</h2><img id='fig-{name}' alt='{name}' "
                        f"src='data:image/png;base64,{encoded}'>")
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>Trial comparison</title>"
            f"<style>{_STYLE}</style></head><body><h1>Trial comparison</h1>{_table(trials)}"
            f"{''.join(sections)}</body></html>")
    (out / "index.html").write_text(page)
    (out / "compare.json").write_text(json.dumps([t.row() for t in trials], indent=2))
    return out / "index.html"
