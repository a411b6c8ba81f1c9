"""The trial model: who walked on what with which controllers, under which
config, when, and what happened (``trial.json`` in the trial directory).

A trial directory holds ``trial.json``, the record ``record.mcap`` and, once
made, ``report/``. Trial ids are unique: UTC start time, subject, and a
random suffix (``20240501T101500Z-subject1-3f9a2c``).
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import subprocess
from datetime import UTC, datetime
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field

from framework.config.models import RunConfig

TRIAL_FILE = "trial.json"
RECORD_FILE = "record.mcap"
REPORT_DIR = "report"
#: Config keys that depend on where the file was loaded from, not on what it says.
_LOCATION_KEYS = ("source_file", "base_dir", "data_files")


class TrialError(Exception):
    """A trial directory is missing, malformed or cannot be created."""


class LossReport(BaseModel):
    """Exact accounting of ring records the recorder could not read."""

    ticks_lost: int = 0
    events_lost: int = 0
    #: lost tick sequence numbers as inclusive [first, last] ranges
    tick_ranges: list[tuple[int, int]] = Field(default_factory=list)

    def add_ticks(self, seqs: list[int]) -> None:
        for seq in seqs:
            self.ticks_lost += 1
            if self.tick_ranges and self.tick_ranges[-1][1] == seq - 1:
                self.tick_ranges[-1] = (self.tick_ranges[-1][0], seq)
            else:
                self.tick_ranges.append((seq, seq))


class TrialInfo(BaseModel):
    """Everything ``trial.json`` says about one trial."""

    trial_id: str
    subject: str
    device: str
    terrain: str = Field(description="terrain preset in simulation, else the site")
    site: str = ""
    hal_mode: str
    controllers: dict[str, str] = Field(description="slot -> active controller at start")
    alternatives: dict[str, list[str]] = Field(default_factory=dict)
    operator: str
    notes: str = ""
    config: dict[str, Any]
    config_hash: str
    project_version: str
    start_utc: str
    stop_utc: str | None = None
    stop_reason: str = ""
    ticks_recorded: int = 0
    events: list[dict[str, Any]] = Field(default_factory=list)
    loss: LossReport = Field(default_factory=LossReport)
    ring: dict[str, Any] = Field(default_factory=dict, description="the loop's ring metadata")
    record_file: str = RECORD_FILE


def config_hash(config: RunConfig) -> str:
    """sha256 of the config's canonical JSON (file location excluded)."""
    data = config.model_dump(mode="json")
    for key in _LOCATION_KEYS:
        data.pop(key, None)
    canonical = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def project_version() -> str:
    """Installed package version plus the git commit when run from a checkout."""
    try:
        version = importlib_metadata.version("prosthesis-control")
    except importlib_metadata.PackageNotFoundError:
        version = "0+unknown"
    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                                capture_output=True, text=True, timeout=5, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return version
    return f"{version}+g{commit.strip()}" if commit.strip() else version


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def new_trial_id(subject: str) -> str:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in subject) or "subject"
    return f"{stamp}-{safe}-{secrets.token_hex(3)}"


def new_trial_info(config: RunConfig) -> TrialInfo:
    """A fresh trial for ``config``, started now."""
    slots = config.controllers.slots
    terrain = config.sim.terrain if config.hal.mode == "sim" else (config.trial.site or "unknown")
    return TrialInfo(
        trial_id=new_trial_id(config.subject.name),
        subject=config.subject.name,
        device=config.device.name,
        terrain=terrain,
        site=config.trial.site,
        hal_mode=config.hal.mode,
        controllers={name: slot.type for name, slot in slots.items()},
        alternatives={name: [a.type for a in slot.alternatives] for name, slot in slots.items()},
        operator=config.trial.operator,
        notes=config.trial.notes,
        config=config.model_dump(mode="json"),
        config_hash=config_hash(config),
        project_version=project_version(),
        start_utc=utc_now(),
    )


def create_trial_dir(parent: Path, info: TrialInfo) -> Path:
    """Make ``parent/<trial_id>`` (never reusing one) and write ``trial.json``."""
    try:
        parent.mkdir(parents=True, exist_ok=True)
        trial_dir = parent / info.trial_id
        trial_dir.mkdir(exist_ok=False)
    except FileExistsError as exc:
        raise TrialError(f"trial directory {parent / info.trial_id} already exists") from exc
    except OSError as exc:
        raise TrialError(f"cannot create trial directory under {parent}: {exc}") from exc
    write_trial_info(trial_dir, info)
    return trial_dir


def write_trial_info(trial_dir: Path, info: TrialInfo) -> None:
    """Atomic replace, so a crash never leaves a half-written trial.json."""
    tmp = trial_dir / f".{TRIAL_FILE}.tmp"
    tmp.write_text(info.model_dump_json(indent=2))
    os.replace(tmp, trial_dir / TRIAL_FILE)


def load_trial_info(trial_dir: Path) -> TrialInfo:
    path = trial_dir / TRIAL_FILE
    if not path.is_file():
        raise TrialError(f"{trial_dir} is not a trial directory (no {TRIAL_FILE})")
    try:
        return TrialInfo.model_validate_json(path.read_text())
    except ValueError as exc:
        raise TrialError(f"{path} is not a valid trial file: {exc}") from exc


def trial_config(info: TrialInfo) -> RunConfig:
    """The run config stored in the trial, validated again."""
    return RunConfig.model_validate(info.config)
