"""Blinded, randomised controller studies (``configs/studies/*.yaml``).

A study compares controllers in one slot over blocks; every block runs one controller
(``trials_per_block`` trials) known to the subject, the operator, the records and the
database only by its code (A, B, C...). Each round runs every controller once in a
random order, so the order is balanced; codes and order come from the study's seed.

The study directory holds:

- ``study.json``: codes, block order, trial ids and ratings per block (what anyone sees);
- ``allocation.json``: code -> controller (mode 0600; read only by ``unblind``);
- ``trials/``: the blinded trial directories and, by default, ``clinic.sqlite``;
- after ``prosthesis study unblind``: ``report.json`` and ``report.html``.
"""

from __future__ import annotations

import copy
import html
import json
import logging
import math
import os
import secrets
import string
from dataclasses import dataclass
from datetime import UTC, datetime
from itertools import combinations
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field, model_validator

from framework.config.base import PluginSpec, StrictModel
from framework.config.loader import read_yaml, validate_model

log = logging.getLogger(__name__)
STUDY_FILE = "study.json"
ALLOCATION_FILE = "allocation.json"
REPORT_JSON = "report.json"
REPORT_HTML = "report.html"
TRIALS_DIR = "trials"
PROJECT_ROOT = Path(__file__).resolve().parents[2]


class StudyError(Exception):
    """A study file or directory is invalid, or a step is out of order."""


class RatingSpec(StrictModel):
    name: str = Field(pattern=r"^[a-z][a-z0-9_]{0,31}$")
    prompt: str
    min: int = 1
    max: int = 10

    @model_validator(mode="after")
    def _range(self) -> RatingSpec:
        if self.max <= self.min:
            raise ValueError(f"rating '{self.name}': max must be above min")
        return self


class SimulatedSubject(StrictModel):
    rating_seed: int = 0
    noise_sd: float = Field(1.0, ge=0.0)
    rmse_worst_rad: float = Field(0.3, gt=0.0, description="mean knee RMSE that rates min")


class StudySpec(StrictModel):
    name: str = Field(pattern=r"^[a-z0-9_]{1,40}$")
    description: str = ""
    base: str = Field(description="run config the trials start from (name in configs/ or path)")
    subject: str = Field("", description="database subject id; empty: the base config's subject")
    slot: str = "knee"
    controllers: list[PluginSpec] = Field(min_length=2, max_length=26)
    rounds: int = Field(2, ge=1, le=50)
    trials_per_block: int = Field(1, ge=1, le=20)
    trial_duration_s: float = Field(8.0, gt=0.0, le=3600.0)
    seed: int
    ratings: list[RatingSpec] = Field(min_length=1)
    simulated_subject: SimulatedSubject = Field(default_factory=SimulatedSubject)
    source_file: str = ""

    @model_validator(mode="after")
    def _distinct(self) -> StudySpec:
        keys = [json.dumps(c.model_dump(), sort_keys=True) for c in self.controllers]
        if len(set(keys)) != len(keys):
            raise ValueError("controllers: the same controller (type and params) is listed twice")
        names = [r.name for r in self.ratings]
        if len(set(names)) != len(names):
            raise ValueError("ratings: names must be unique")
        return self

    def base_path(self) -> Path:
        here = Path(self.source_file).resolve().parent if self.source_file else Path.cwd()
        for candidate in (Path(self.base), here / self.base):
            if candidate.is_file():
                return candidate
        for root in (here, PROJECT_ROOT / "configs"):
            found = root / f"{self.base}.yaml"
            if found.is_file():
                return found
        raise StudyError(f"study '{self.name}': no base run config '{self.base}' (searched "
                         f"{here} and {PROJECT_ROOT / 'configs'})")


def load_study(path: Path) -> StudySpec:
    data, lines = read_yaml(path)
    data["source_file"] = str(path)
    return validate_model(StudySpec, data, str(path), lines)


@dataclass(frozen=True)
class Plan:
    codes: dict[str, PluginSpec]
    #: block number (1-based) -> (round, code)
    blocks: list[tuple[int, str]]


def make_plan(spec: StudySpec) -> Plan:
    """Codes and block order from the seed: a random code per controller, and each round a
    random permutation of the codes (every controller once per round)."""
    rng = np.random.default_rng(spec.seed)
    n = len(spec.controllers)
    letters = list(string.ascii_uppercase[:n])
    order = rng.permutation(n)
    codes = {letters[i]: spec.controllers[int(order[i])] for i in range(n)}
    blocks = []
    for r in range(spec.rounds):
        for j in rng.permutation(n):
            blocks.append((r + 1, letters[int(j)]))
    return Plan(codes, blocks)


# -- the study directory ----------------------------------------------------------
def _write_json(path: Path, data: Any, mode: int = 0o644) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.chmod(tmp, mode)
    os.replace(tmp, path)


def read_study(directory: Path) -> dict[str, Any]:
    path = directory / STUDY_FILE
    if not path.is_file():
        raise StudyError(f"{directory} is not a study directory (no {STUDY_FILE})")
    data: dict[str, Any] = json.loads(path.read_text())
    return data


def write_study(directory: Path, state: dict[str, Any]) -> None:
    _write_json(directory / STUDY_FILE, state)


def prepare_study(spec: StudySpec, out: Path) -> dict[str, Any]:
    """Create the study directory: the public plan (codes only) and the sealed allocation."""
    if (out / STUDY_FILE).exists():
        raise StudyError(f"{out} already holds a study ({STUDY_FILE}): choose a new directory")
    plan = make_plan(spec)
    out.mkdir(parents=True, exist_ok=True)
    (out / TRIALS_DIR).mkdir(exist_ok=True)
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    study_id = f"{spec.name}-{stamp}-{secrets.token_hex(3)}"
    base = spec.base_path()
    from framework.config.loader import load_config

    subject = spec.subject or load_config(base, check_plugins=False).subject.name
    state = {
        "study_id": study_id, "name": spec.name, "description": spec.description,
        "subject": subject, "slot": spec.slot, "codes": sorted(plan.codes),
        "rounds": spec.rounds, "trials_per_block": spec.trials_per_block,
        "ratings": [r.model_dump() for r in spec.ratings], "status": "blinded",
        "blocks": [{"block": i + 1, "round": r, "code": code, "trials": [], "ratings": {}}
                   for i, (r, code) in enumerate(plan.blocks)],
        "base_config": str(base), "trial_duration_s": spec.trial_duration_s,
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    allocation = {"study_id": study_id, "seed": spec.seed, "slot": spec.slot,
                  "codes": {c: s.model_dump() for c, s in plan.codes.items()}}
    _write_json(out / ALLOCATION_FILE, allocation, mode=0o600)
    write_study(out, state)
    return state


def record_rating(directory: Path, block: int, ratings: dict[str, float]) -> dict[str, Any]:
    """Store the subject's ratings of one block (each within its declared range)."""
    state = read_study(directory)
    if state["status"] != "blinded":
        raise StudyError("the study is unblinded: ratings are closed")
    blocks = {b["block"]: b for b in state["blocks"]}
    if block not in blocks:
        raise StudyError(f"no block {block} (blocks 1..{len(blocks)})")
    specs = {r["name"]: r for r in state["ratings"]}
    unknown = sorted(set(ratings) - set(specs))
    if unknown:
        raise StudyError(f"unknown rating(s) {unknown}: the study rates {sorted(specs)}")
    for name, value in ratings.items():
        lo, hi = specs[name]["min"], specs[name]["max"]
        if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
            raise StudyError(f"rating '{name}' must be a number in [{lo}, {hi}], got {value!r}")
    blocks[block]["ratings"].update({k: float(v) for k, v in ratings.items()})
    write_study(directory, state)
    return blocks[block]


def _allocation(directory: Path) -> dict[str, Any]:
    path = directory / ALLOCATION_FILE
    if not path.is_file():
        raise StudyError(f"{directory}: no {ALLOCATION_FILE}: the study cannot be unblinded")
    data: dict[str, Any] = json.loads(path.read_text())
    return data


# -- running a study in simulation -------------------------------------------------
def block_config(spec: StudySpec, state: dict[str, Any], block: dict[str, Any],
                 controller: PluginSpec, index: int, telemetry_name: str) -> Any:
    """The run config of one trial of a block: the base with the block's controller, its
    code and the study in ``trial``, no alternatives (a swap would unblind)."""
    from framework.config.loader import load_config

    rate_guess = 2000.0
    overrides = [
        f"controllers.{spec.slot}.type={controller.type}",
        f"controllers.{spec.slot}.params={json.dumps(controller.params)}",
        f"controllers.{spec.slot}.alternatives=[]",
        f"duration_s={spec.trial_duration_s}",
        "scheduler.realtime=false", "dashboard.enabled=false", "recording.enabled=false",
        f"telemetry.name={telemetry_name}",
        f"telemetry.capacity={int(min(1 << 22, 2 ** math.ceil(math.log2(spec.trial_duration_s * rate_guess + 64))))}",
        f"trial.subject_id={state['subject']}", f"trial.study_id={state['study_id']}",
        f"trial.study_block={block['block']}", f"trial.study_code={block['code']}",
        f"sim.seed={spec.seed % 100000 + 100 * block['round'] + index}",
    ]
    return load_config(spec.base_path(), overrides)


def save_blinded_trial(trials_dir: Path, config: Any, ticks: np.ndarray,
                       events: list[dict[str, Any]], summary: dict[str, Any], db: Any) -> str:
    """Write a simulated trial as the recorder would for a blinded study: codes only in
    ``trial.json``, the MCAP metadata and events; its database row from start to stop."""
    from framework.clinic.blinding import blind_event, blind_info, secret_names
    from framework.clinic.outcome import outcome_from_ticks
    from framework.clinic.registration import TrialRegistration, clinic_trial_info
    from framework.trial.mcap_io import TrialWriter
    from framework.trial.model import (
        RECORD_FILE,
        create_trial_dir,
        utc_now,
        write_trial_info,
    )
    from framework.trial.recorder import config_hash_blinded

    code = config.trial.study_code
    info = clinic_trial_info(config)
    real_hash = info.config_hash
    info = blind_info(info, code)
    info.config_hash = config_hash_blinded(info)
    trial_dir = create_trial_dir(trials_dir, info)
    TrialRegistration(config, trial_dir, info).start(db)
    names = secret_names(config)
    events = [blind_event(e, names, code) for e in events]
    writer = TrialWriter(trial_dir / RECORD_FILE, flush_interval_s=1e9, device=config.device)
    writer.add_metadata("trial", {"trial_id": info.trial_id, "subject": info.subject,
                                  "device": info.device, "terrain": info.terrain,
                                  "config_hash": info.config_hash, "study_code": code})
    writer.add_metadata("config", {"json": json.dumps(info.config)})
    writer.write_ticks(ticks)
    for event in events:
        writer.write_event(event)
    writer.finish()
    reason = str(summary.get("stop_reason", ""))
    info.stop_utc, info.stop_reason, info.ticks_recorded, info.events = utc_now(), reason, len(ticks), events
    write_trial_info(trial_dir, info)
    db.complete_trial(info.trial_id, outcome_from_ticks(ticks, events, stop_reason=reason))
    _seal_hash(trials_dir.parent, info.trial_id, real_hash)
    return info.trial_id


def _seal_hash(directory: Path, trial_id: str, real_hash: str) -> None:
    allocation = _allocation(directory)
    allocation.setdefault("config_hashes", {})[trial_id] = real_hash
    _write_json(directory / ALLOCATION_FILE, allocation, mode=0o600)


def synthetic_rating(spec: StudySpec, rating: RatingSpec, block: int, rmse: float | None,
                     fell: bool) -> float:
    """The simulated subject's rating (model fixed in the study file, seeded per block)."""
    sim = spec.simulated_subject
    names = [r.name for r in spec.ratings]
    rng = np.random.default_rng([sim.rating_seed, block, names.index(rating.name)])
    noise = float(rng.normal(0.0, sim.noise_sd))
    if fell or rmse is None or not math.isfinite(rmse):
        return float(rating.min)
    value = rating.max - (rating.max - rating.min) * rmse / sim.rmse_worst_rad + noise
    return float(min(rating.max, max(rating.min, round(value))))


def run_study(study_file: Path, out: Path, database: str = "") -> dict[str, Any]:
    """Run a whole study with the simulated subject; returns the study state (codes only)."""
    from framework.clinic.db import TrialDatabase
    from framework.trial.executors import simulate

    spec = load_study(study_file)
    state = prepare_study(spec, out)
    allocation = _allocation(out)
    codes = {c: PluginSpec.model_validate(s) for c, s in allocation["codes"].items()}
    db = TrialDatabase.open(database, out / TRIALS_DIR)
    state["database"] = db.url  # unblinding finds the rows where the study wrote them
    write_study(out, state)
    try:
        base = spec.base_path()
        from framework.config.loader import load_config

        base_subject = load_config(base, check_plugins=False).subject
        db.ensure_subject(state["subject"], height_m=base_subject.height_m,
                          mass_kg=base_subject.mass_kg, side="unknown",
                          notes=f"simulated subject of study {state['study_id']}")
        for block in state["blocks"]:
            outcomes = []
            for index in range(spec.trials_per_block):
                name = f"st{os.getpid()}_{secrets.token_hex(3)}"
                config = block_config(spec, state, block, codes[block["code"]], index, name)
                ticks, events, summary = simulate(config)
                trial_id = save_blinded_trial(out / TRIALS_DIR, config, ticks, events, summary, db)
                block["trials"].append(trial_id)
                outcomes.append(db.require_trial(trial_id))
                log.info("study %s block %d (%s): trial %s", state["study_id"], block["block"],
                         block["code"], trial_id)
            rmse = _mean([_trial_rmse(t) for t in outcomes])
            fell = any((t.falls or 0) > 0 for t in outcomes)
            write_study(out, state)
            for rating in spec.ratings:
                block["ratings"][rating.name] = synthetic_rating(spec, rating, block["block"],
                                                                 rmse, fell)
            write_study(out, state)
    finally:
        db.close()
    return state


def _trial_rmse(row: Any) -> float | None:
    values = [v for v in (row.knee_rmse_stance, row.knee_rmse_swing) if v is not None]
    return sum(values) / len(values) if len(values) == 2 else None


def _mean(values: list[float | None]) -> float | None:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return sum(finite) / len(finite) if finite else None


# -- unblinding ---------------------------------------------------------------------
def _paired(a: list[float], b: list[float]) -> dict[str, Any]:
    from scipy import stats

    pairs = [(x, y) for x, y in zip(a, b, strict=True) if math.isfinite(x) and math.isfinite(y)]
    out: dict[str, Any] = {"n_pairs": len(pairs)}
    if len(pairs) < 2:
        out["note"] = "fewer than 2 complete pairs: no test"
        return out
    x = np.array([p[0] for p in pairs])
    y = np.array([p[1] for p in pairs])
    diff = x - y
    out["mean_difference"] = float(np.mean(diff))
    if np.allclose(diff, diff[0]):
        out["note"] = "identical differences in every pair: t undefined"
        return out
    t = stats.ttest_rel(x, y)
    out["t_test"] = {"statistic": float(t.statistic), "p_value": float(t.pvalue)}
    if np.count_nonzero(diff) >= 1:
        w = stats.wilcoxon(x, y, zero_method="zsplit")
        out["wilcoxon"] = {"statistic": float(w.statistic), "p_value": float(w.pvalue)}
    return out


def unblind(directory: Path, database: str = "", operator: str = "") -> Path:
    """Write the study report (per-controller RMSE and ratings, paired tests by round),
    replace the codes by the controllers in the database, and mark the study unblinded."""
    from framework.clinic.db import TrialDatabase

    state = read_study(directory)
    allocation = _allocation(directory)
    codes: dict[str, dict[str, Any]] = allocation["codes"]
    slot = state["slot"]
    db = TrialDatabase.open(database or state.get("database", ""), directory / TRIALS_DIR)
    try:
        per_block: list[dict[str, Any]] = []
        for block in state["blocks"]:
            rows = [db.require_trial(t) for t in block["trials"]]
            per_block.append({
                **block, "controller": codes[block["code"]]["type"],
                "stance_rmse_rad": _mean([r.knee_rmse_stance for r in rows]),
                "swing_rmse_rad": _mean([r.knee_rmse_swing for r in rows]),
                "falls": sum(int(r.falls or 0) for r in rows),
                "steps": sum(int(r.steps or 0) for r in rows)})
        missing = [b["block"] for b in per_block if not b["trials"]]
        if missing:
            raise StudyError(f"blocks {missing} have no trials: run them before unblinding")
        metrics = ["stance_rmse_rad", "swing_rmse_rad"] + [f"rating_{r['name']}" for r in state["ratings"]]

        def value(block: dict[str, Any], metric: str) -> float:
            v = block["ratings"].get(metric[7:]) if metric.startswith("rating_") else block[metric]
            return float(v) if v is not None else float("nan")

        summary: dict[str, Any] = {}
        for code, ctrl in sorted(codes.items()):
            mine = [b for b in per_block if b["code"] == code]
            entry: dict[str, Any] = {"code": code, "controller": ctrl, "blocks": len(mine),
                                     "falls": sum(b["falls"] for b in mine),
                                     "steps": sum(b["steps"] for b in mine)}
            for metric in metrics:
                vals = np.array([value(b, metric) for b in mine])
                finite = vals[np.isfinite(vals)]
                entry[metric] = {"mean": float(np.mean(finite)) if finite.size else None,
                                 "sd": float(np.std(finite, ddof=1)) if finite.size > 1 else None,
                                 "n": int(finite.size)}
            summary[code] = entry
        tests: list[dict[str, Any]] = []
        rounds = sorted({b["round"] for b in per_block})
        by_round = {(b["round"], b["code"]): b for b in per_block}
        for a, b in combinations(sorted(codes), 2):
            pair: dict[str, Any] = {"a": a, "b": b, "a_controller": codes[a]["type"],
                                    "b_controller": codes[b]["type"], "metrics": {}}
            for metric in metrics:
                xa = [value(by_round[(r, a)], metric) for r in rounds]
                xb = [value(by_round[(r, b)], metric) for r in rounds]
                pair["metrics"][metric] = _paired(xa, xb)
            tests.append(pair)
        friedman: dict[str, Any] = {}
        if len(codes) >= 3:
            from scipy import stats

            for metric in metrics:
                table = np.array([[value(by_round[(r, c)], metric) for c in sorted(codes)]
                                  for r in rounds])
                complete = table[np.all(np.isfinite(table), axis=1)]
                if complete.shape[0] >= 2:
                    res = stats.friedmanchisquare(*complete.T)
                    friedman[metric] = {"statistic": float(res.statistic),
                                        "p_value": float(res.pvalue), "n_rounds": int(complete.shape[0])}
                else:
                    friedman[metric] = {"note": "fewer than 2 complete rounds", "n_rounds": int(complete.shape[0])}
        report = {"study_id": state["study_id"], "name": state["name"], "subject": state["subject"],
                  "slot": slot, "unblinded_utc": datetime.now(UTC).isoformat(timespec="seconds"),
                  "unblinded_by": operator, "allocation": codes, "blocks": per_block,
                  "controllers": summary, "paired_tests": tests, "friedman": friedman,
                  "pairing": "blocks paired by round (each round runs every controller once)"}
        _write_json(directory / REPORT_JSON, report)
        (directory / REPORT_HTML).write_text(_report_html(report, metrics))
        db.unblind(state["study_id"], {c: {slot: s["type"]} for c, s in codes.items()})
    finally:
        db.close()
    state["status"] = "unblinded"
    state["unblinded_utc"] = report["unblinded_utc"]
    write_study(directory, state)
    return directory / REPORT_HTML


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    return f"{v:.4g}" if isinstance(v, float) else html.escape(str(v))


def _report_html(report: dict[str, Any], metrics: list[str]) -> str:
    head = "".join(f"<th>{html.escape(m)} mean ± sd (n)</th>" for m in metrics)
    rows = []
    for code, e in report["controllers"].items():
        cells = "".join(f"<td>{_fmt(e[m]['mean'])} ± {_fmt(e[m]['sd'])} ({e[m]['n']})</td>"
                        for m in metrics)
        rows.append(f"<tr><td>{code}</td><td>{html.escape(e['controller']['type'])}</td>"
                    f"<td>{e['blocks']}</td><td>{e['falls']}</td>{cells}</tr>")
    tests = []
    for t in report["paired_tests"]:
        for m, r in t["metrics"].items():
            tt = r.get("t_test", {})
            ww = r.get("wilcoxon", {})
            tests.append(f"<tr><td>{t['a']} vs {t['b']}</td><td>{html.escape(m)}</td>"
                         f"<td>{r['n_pairs']}</td><td>{_fmt(r.get('mean_difference'))}</td>"
                         f"<td>{_fmt(tt.get('p_value'))}</td><td>{_fmt(ww.get('p_value'))}</td>"
                         f"<td>{html.escape(r.get('note', ''))}</td></tr>")
    blocks = "".join(
        f"<tr><td>{b['block']}</td><td>{b['round']}</td><td>{b['code']}</td>"
        f"<td>{html.escape(b['controller'])}</td><td>{_fmt(b['stance_rmse_rad'])}</td>"
        f"<td>{_fmt(b['swing_rmse_rad'])}</td><td>{b['falls']}</td>"
        f"<td>{html.escape(json.dumps(b['ratings']))}</td></tr>" for b in report["blocks"])
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto}table{border-collapse:"
             "collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px}")
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>Study {html.escape(report['study_id'])}"
            f"</title><style>{style}</style></head><body><h1>Study {html.escape(report['name'])} (unblinded)</h1>"
            f"<p>{html.escape(report['study_id'])}, subject {html.escape(report['subject'])}; "
            f"{html.escape(report['pairing'])}.</p><h2>Per controller</h2><table id='per-controller'>"
            f"<tr><th>code</th><th>controller</th><th>blocks</th><th>falls</th>{head}</tr>{''.join(rows)}"
            f"</table><h2>Paired tests</h2><table id='paired'><tr><th>pair</th><th>metric</th><th>pairs</th>"
            f"<th>mean difference</th><th>paired t p</th><th>Wilcoxon p</th><th>note</th></tr>{''.join(tests)}"
            f"</table><h2>Blocks</h2><table id='blocks'><tr><th>block</th><th>round</th><th>code</th>"
            f"<th>controller</th><th>RMSE stance</th><th>RMSE swing</th><th>falls</th><th>ratings</th></tr>"
            f"{blocks}</table></body></html>")


def blinded_view(directory: Path) -> dict[str, Any]:
    """What the dashboard's study panel shows: the plan with codes only (no allocation)."""
    state = copy.deepcopy(read_study(directory))
    state.pop("base_config", None)
    state.pop("database", None)
    return state


def study_dirs(root: Path) -> list[Path]:
    return sorted(p.parent for p in root.glob(f"*/{STUDY_FILE}"))



# -- one block of a live study ------------------------------------------------------
def run_block(directory: Path, block_number: int, config_path: Path, overrides: list[str],
              duration_s: float | None = None) -> dict[str, Any]:
    """Run one trial of a block through ``prosthesis run`` machinery (loop here, recorder
    as its child) with the block's controller taken from the sealed allocation; the record
    and the database get only the code. Returns the block (codes only).

    The dashboard runs if the config enables it: in a blinded block it shows the hidden
    slot only by its code (metadata, events, controller panel) and refuses swaps and gain
    changes there."""
    from framework.run import run

    state = read_study(directory)
    if state["status"] != "blinded":
        raise StudyError("the study is unblinded: no more blocks")
    blocks = {b["block"]: b for b in state["blocks"]}
    if block_number not in blocks:
        raise StudyError(f"no block {block_number} (blocks 1..{len(blocks)})")
    block = blocks[block_number]
    if len(block["trials"]) >= int(state.get("trials_per_block", 1)):
        raise StudyError(f"block {block_number} already has its {len(block['trials'])} trial(s)")
    allocation = _allocation(directory)
    controller = PluginSpec.model_validate(allocation["codes"][block["code"]])
    slot = state["slot"]
    trials_dir = directory / TRIALS_DIR
    forced = [
        f"controllers.{slot}.type={controller.type}",
        f"controllers.{slot}.params={json.dumps(controller.params)}",
        f"controllers.{slot}.alternatives=[]",
        "recording.enabled=true",
        f"trial.subject_id={state['subject']}", f"trial.study_id={state['study_id']}",
        f"trial.study_block={block_number}", f"trial.study_code={block['code']}",
    ]
    if state.get("database"):
        forced.append(f"recording.database={state['database']}")
    summary = run(str(config_path), [*overrides, *forced], duration_s=duration_s,
                  record_dir=str(trials_dir))
    trial_dir = summary.get("trial_dir")
    if not trial_dir:
        raise StudyError("the block's trial was not recorded (no trial directory)")
    state = read_study(directory)  # re-read: ratings may have been entered meanwhile
    target = next(b for b in state["blocks"] if b["block"] == block_number)
    target["trials"].append(Path(trial_dir).name)
    write_study(directory, state)
    return target
