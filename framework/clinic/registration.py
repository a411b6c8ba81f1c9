"""The recorder's side of the trial database: the row at start, the outcome at stop.

Runs in the recorder process (never the control process). The database is a
convenience index over the records: if it cannot be reached the trial is still
recorded, and the error is logged and kept in ``error``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any

from framework.clinic.db import DatabaseError, TrialDatabase, TrialOutcome
from framework.config.models import RunConfig
from framework.trial.model import TrialInfo

log = logging.getLogger(__name__)
BLINDED_SLOT = "knee"


def params_hash(spec: Any) -> str:
    """sha256 of a slot's controller type and params (canonical JSON)."""
    data = {"type": spec.type, "params": spec.params}
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


def subject_id_of(config: RunConfig) -> str:
    return config.trial.subject_id or config.subject.name


class TrialRegistration:
    """Writes one trial's row; every failure is logged, never raised into the recorder."""

    def __init__(self, config: RunConfig, trial_dir: Path, info: TrialInfo) -> None:
        self.config = config
        self.trial_dir = trial_dir.resolve()
        self.info = info
        self.db: TrialDatabase | None = None
        self.error = ""
        self.repaired: list[str] = []
        self._owns_db = False

    def start(self, db: TrialDatabase | None = None) -> bool:
        """Write the row (``db``: an open database, else the config's, repaired first)."""
        if db is None and not self.config.recording.database_enabled:
            return False
        try:
            if db is None:
                self.db = TrialDatabase.open(self.config.recording.database, self.trial_dir.parent)
                self._owns_db = True
                self.repaired = self.db.repair_stale()
            else:
                self.db = db
            subject = subject_id_of(self.config)
            spec = self.config.subject
            from_file = subject == spec.name
            self.db.ensure_subject(subject, height_m=spec.height_m if from_file else None,
                                   mass_kg=spec.mass_kg if from_file else None, side="unknown",
                                   notes=f"created by the recorder for trial {self.info.trial_id}")
            slots = self.config.controllers.slots
            study = self.config.trial
            self.db.start_trial(
                trial_id=self.info.trial_id, subject_id=subject, device=self.info.device,
                operator=self.info.operator, site=self.info.site, terrain=self.info.terrain,
                hal_mode=self.info.hal_mode, controllers=dict(self.info.controllers),
                params_hash={} if study.study_code else
                {name: params_hash(slot) for name, slot in slots.items()},
                knee_controller=self.info.controllers.get(BLINDED_SLOT, ""),
                start_utc=self.info.start_utc, record_path=str(self.trial_dir),
                config_hash=self.info.config_hash, pid=os.getpid(), study_id=study.study_id,
                study_block=study.study_block if study.study_id else None,
                study_code=study.study_code, blinded=bool(study.study_code))
            return True
        except DatabaseError as exc:
            self._failed(exc)
        except Exception as exc:  # a driver error of any kind: the record matters more
            self._failed(exc)
        return False

    def set_subject(self, subject_id: str) -> bool:
        """The dashboard chose the trial's subject: move the row to it (created if new)."""
        if self.db is None:
            return False
        try:
            self.db.ensure_subject(subject_id, height_m=None, mass_kg=None, side="unknown",
                                   notes=f"named on the dashboard in trial {self.info.trial_id}")
            self.db.reassign_trial(self.info.trial_id, subject_id)
            return True
        except Exception as exc:
            self._failed(exc)
            return False

    def complete(self, outcome: TrialOutcome) -> bool:
        if self.db is None:
            return False
        try:
            self.db.complete_trial(self.info.trial_id, outcome)
            return True
        except Exception as exc:
            self._failed(exc)
            return False
        finally:
            if self._owns_db:
                self.db.close()

    def _failed(self, exc: Exception) -> None:
        self.error = f"{type(exc).__name__}: {exc}"
        log.error("trial database: %s (the trial is recorded all the same)", self.error)


def clinic_trial_info(config: RunConfig) -> TrialInfo:
    """``new_trial_info`` with the database subject: the trial's id and subject are the
    pseudonymous ``trial.subject_id`` when the run names one."""
    from framework.trial.model import new_trial_id, new_trial_info

    info = new_trial_info(config)
    if config.trial.subject_id:
        info.subject = config.trial.subject_id
        info.trial_id = new_trial_id(config.trial.subject_id)
    return info
