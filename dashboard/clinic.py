"""The clinic's part of the dashboard: subjects and trial history from the trial
database, the comparison view's data, live per-step metrics and the blinded study
panel (codes only until an operator unblinds).

The database is the one the recorder writes (``recording.database``, else
``PROSTHESIS_DATABASE_URL``, else ``<recording.dir>/clinic.sqlite``). The study panel
shows the study directory named by ``PROSTHESIS_STUDY_DIR``. Per-step metrics come
from this process's own reader of the telemetry ring (a thread), so nothing here
touches the control loop.
"""

# no `from __future__ import annotations`: FastAPI must see the role dependencies as objects

import asyncio
import logging
import math
import os
import threading
from pathlib import Path
from typing import Any, Literal

import numpy as np
from fastapi import FastAPI, HTTPException, Query
from pydantic import BaseModel, ConfigDict, Field

from framework.clinic.errors import DatabaseError
from framework.clinic.steps import StepTracker
from framework.config.models import RunConfig

log = logging.getLogger(__name__)
STUDY_ENV = "PROSTHESIS_STUDY_DIR"


def _r(*codes: int) -> dict[int | str, dict[str, Any]]:
    from dashboard.schemas import ErrorBody

    text = {401: "missing or invalid credentials", 403: "the caller's role may not do this",
            404: "no such subject, trial or study", 409: "conflicts with what is stored",
            422: "invalid input (the detail names the field)", 503: "trial database unavailable"}
    return {c: {"model": ErrorBody, "description": text[c]} for c in codes}


READ = _r(401, 422, 503)
READ_404 = _r(401, 404, 409, 422, 503)
WRITE = _r(401, 403, 404, 409, 422, 503)
PROFILE_POINTS = 51


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SubjectCreate(_Strict):
    id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9._-]+$",
                    description="pseudonymous id (no names)")
    side: Literal["left", "right"]
    height_m: float | None = Field(None, gt=0.5, lt=2.5)
    mass_kg: float | None = Field(None, gt=10.0, lt=250.0)
    notes: str = Field("", max_length=200)


class RatingsRequest(_Strict):
    ratings: dict[str, float] = Field(min_length=1)


class StepFeed:
    """A thread that follows the telemetry ring and keeps per-step metrics."""

    def __init__(self, config: RunConfig, poll_s: float = 0.2) -> None:
        self.config = config
        self.poll_s = poll_s
        self.tracker = StepTracker()
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="dashboard-steps", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        from framework.telemetry import RingError, TelemetryReader

        reader = None
        next_seq = 0
        while not self._stop.is_set():
            if reader is None:
                try:
                    reader = TelemetryReader(self.config.telemetry.name)
                    next_seq = max(0, reader.ticks.write_seq - reader.ticks.capacity + 1)
                except (RingError, FileNotFoundError, OSError):
                    reader = None
                    self._stop.wait(self.config.dashboard.attach_retry_s)
                    continue
            try:
                result = reader.ticks.read(next_seq, max_records=reader.ticks.capacity)
            except Exception:  # the ring went away under us: attach again
                reader.close()
                reader = None
                continue
            if result.records.size:
                next_seq = result.next_seq
                with self.lock:
                    self.tracker.add(result.records)
            elif reader.ticks.producer_closed:
                reader.close()
                reader = None
                with self.lock:
                    self.tracker = StepTracker()  # a new run starts its own steps
            self._stop.wait(self.poll_s)
        if reader is not None:
            reader.close()

    def snapshot(self, since: int) -> dict[str, Any]:
        with self.lock:
            steps = [s.as_dict() for s in self.tracker.steps if s.step > since]
            return {"count": self.tracker.count, "loop_steps": self.tracker.loop_steps,
                    "steps": steps}


#: Comparisons computed at once. Each reads whole trial records (up to 8 of them) into memory
#: and decodes them; unbounded, any viewer's requests could fill the memory or the worker
#: threads of the process that serves the e-stop. Beyond this: 503 at once, as password checks.
COMPARE_CONCURRENCY = 2


class Clinic:
    def __init__(self, config: RunConfig) -> None:
        self.config = config
        self.steps = StepFeed(config)
        self.comparisons = threading.BoundedSemaphore(COMPARE_CONCURRENCY)
        self._db: Any = None
        self._db_lock = threading.Lock()
        study = os.environ.get(STUDY_ENV, "")
        self.study_dir = Path(study) if study else None

    def db(self) -> Any:
        with self._db_lock:
            if self._db is None:
                from framework.clinic.db import TrialDatabase

                try:
                    self._db = TrialDatabase.open(self.config.recording.database,
                                                  self.config.recording.dir)
                except DatabaseError as exc:
                    raise HTTPException(503, f"trial database unavailable: {exc}") from exc
            return self._db

    def close(self) -> None:
        self.steps.stop()
        if self._db is not None:
            self._db.close()


def _finite(values: np.ndarray) -> list[float | None]:
    return [float(v) if math.isfinite(v) else None for v in values.tolist()]


def _profiles(p: Any) -> dict[str, Any]:
    from framework.trial.scoring import STANCE, SWING

    idx = np.linspace(0, len(p.knee[STANCE].tau) - 1, PROFILE_POINTS).round().astype(int)
    out: dict[str, Any] = {}
    for name, domain in (("stance", STANCE), ("swing", SWING)):
        out[name] = {"tau": _finite(p.knee[domain].tau[idx]), "cycles": p.knee[domain].cycles,
                     "knee_mean": _finite(p.knee[domain].mean[idx]),
                     "knee_sd": _finite(p.knee[domain].std[idx]),
                     "desired_mean": _finite(p.desired[domain].mean[idx]),
                     "torque_mean": _finite(p.torque[domain].mean[idx]),
                     "torque_sd": _finite(p.torque[domain].std[idx])}
    return out


def install(app: FastAPI, dash: Any, viewer: Any, operator: Any) -> Clinic:
    """Add the clinic's endpoints and pages; ``viewer``/``operator``: the role dependencies."""
    clinic = Clinic(dash.config)
    app.state.clinic = clinic
    clinic.steps.start()
    stop = dash.stop

    def stop_with_clinic() -> None:  # the step reader and the database go with the dashboard
        clinic.close()
        stop()

    dash.stop = stop_with_clinic

    @app.get("/api/subjects", tags=["clinic"], responses=READ)
    async def list_subjects(who: viewer) -> list[dict[str, Any]]:
        """Subjects of the trial database with their number of trials."""
        def work() -> list[dict[str, Any]]:
            db = clinic.db()
            return [{**s.as_dict(), "trials": len(db.trials(subject=s.id))} for s in db.subjects()]
        return await asyncio.to_thread(work)

    @app.post("/api/subjects", status_code=201, tags=["clinic"], responses=WRITE)
    async def create_subject(who: operator, body: SubjectCreate) -> dict[str, Any]:
        """Create a subject (operator)."""
        def work() -> dict[str, Any]:
            try:
                row = clinic.db().add_subject(body.id, side=body.side, height_m=body.height_m,
                                              mass_kg=body.mass_kg, notes=body.notes)
            except DatabaseError as exc:
                raise HTTPException(409 if "already exists" in str(exc) else 422, str(exc)) from exc
            result: dict[str, Any] = row.as_dict()
            return result
        return await asyncio.to_thread(work)

    @app.get("/api/subjects/{subject_id}", tags=["clinic"], responses=READ_404)
    async def subject_history(who: viewer, subject_id: str) -> dict[str, Any]:
        """A subject's sessions and trials (the history page)."""
        def work() -> dict[str, Any]:
            db = clinic.db()
            subject = db.get_subject(subject_id)
            if subject is None:
                raise HTTPException(404, f"no subject '{subject_id}' in the trial database")
            return {**subject.as_dict(), "sessions": [v.as_dict() for v in db.sessions_of(subject_id)],
                    "trials": [t.as_dict() for t in db.trials(subject=subject_id)]}
        return await asyncio.to_thread(work)

    @app.get("/api/compare", tags=["clinic"], responses=READ_404)
    async def compare(who: viewer, ids: str = Query(..., description="comma-separated trial ids")
                      ) -> dict[str, Any]:
        """Knee and torque profiles over phase (mean, sd) and RMSE of two or more trials."""
        from framework.clinic.compare import CompareError, trial_profiles

        wanted = [i for i in ids.split(",") if i]
        if not 2 <= len(wanted) <= 8:
            raise HTTPException(422, f"ids: give 2 to 8 trial ids, got {len(wanted)}")

        if not clinic.comparisons.acquire(blocking=False):
            raise HTTPException(503, f"{COMPARE_CONCURRENCY} comparisons are being computed: try again",
                                headers={"Retry-After": "1"})

        def compare_trials() -> dict[str, Any]:
            db = clinic.db()
            out = []
            for trial_id in wanted:
                row = db.get_trial(trial_id)
                if row is None:
                    raise HTTPException(404, f"no trial '{trial_id}' in the trial database")
                try:
                    p = trial_profiles(row)
                except CompareError as exc:
                    raise HTTPException(409, str(exc)) from exc
                out.append({**p.row(), "profiles": _profiles(p)})
            return {"trials": out}

        try:  # released here, not in the thread: a request cancelled before it ran must not keep a place
            return await asyncio.to_thread(compare_trials)
        finally:
            clinic.comparisons.release()

    @app.get("/api/steps", tags=["clinic"], responses=READ)
    async def steps(who: viewer, since: int = Query(0, ge=0, le=2**31)) -> dict[str, Any]:
        """Per-step metrics of the running trial (steps after ``since``)."""
        return clinic.steps.snapshot(since)

    def _study_dir() -> Path:
        if clinic.study_dir is None:
            raise HTTPException(404, f"no study on this dashboard (set {STUDY_ENV})")
        return clinic.study_dir

    @app.get("/api/study", tags=["study"], responses=READ_404)
    async def study(who: viewer) -> dict[str, Any]:
        """The study plan with codes only; after unblinding also the per-code controllers."""
        import json

        from framework.clinic.study import REPORT_JSON, StudyError, blinded_view

        directory = _study_dir()
        try:
            view = blinded_view(directory)
        except StudyError as exc:
            raise HTTPException(404, str(exc)) from exc
        report = directory / REPORT_JSON
        if view["status"] == "unblinded" and report.is_file():
            data = json.loads(report.read_text())
            view["unblinded"] = {c: {"controller": e["controller"]["type"],
                                     "stance_rmse_rad": e["stance_rmse_rad"]["mean"],
                                     "swing_rmse_rad": e["swing_rmse_rad"]["mean"],
                                     "falls": e["falls"]}
                                 for c, e in data["controllers"].items()}
        return view

    @app.post("/api/study/blocks/{block}/ratings", tags=["study"], responses=WRITE)
    async def rate(who: operator, block: int, body: RatingsRequest) -> dict[str, Any]:
        """Enter the subject's ratings of one block (operator)."""
        from framework.clinic.study import StudyError, record_rating

        try:
            result: dict[str, Any] = await asyncio.to_thread(record_rating, _study_dir(), block,
                                                             dict(body.ratings))
        except StudyError as exc:
            raise HTTPException(422, str(exc)) from exc
        return result

    @app.post("/api/study/unblind", tags=["study"], responses=WRITE)
    async def unblind(who: operator) -> dict[str, Any]:
        """Unblind the study (operator): writes the report and names the controllers."""
        from framework.clinic.study import StudyError
        from framework.clinic.study import unblind as do_unblind

        directory = _study_dir()
        try:
            # the study's own database (recorded in study.json when it ran)
            await asyncio.to_thread(do_unblind, directory, "", who.name)
        except (StudyError, DatabaseError) as exc:
            raise HTTPException(409, str(exc)) from exc
        return await study(who)

    return clinic
