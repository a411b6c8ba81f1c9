"""The clinic's dashboard endpoints over HTTP: roles, validation, the database behind
them, per-step metrics from the running loop."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from fastapi.testclient import TestClient

from dashboard.api import create_app
from dashboard.server import Dashboard
from framework.clinic.db import TrialDatabase
from framework.config.loader import load_config
from tests.dashboard.conftest import OP, VIEW, wait_for, write_config
from tests.dashboard.synthetic import SyntheticLoop


@pytest.fixture
def client(tmp_path: Path, telemetry_name: str) -> Iterator[TestClient]:
    path = write_config(tmp_path / "trial.yaml", telemetry_name)
    data = yaml.safe_load(path.read_text())
    data["recording"] = {"dir": str(tmp_path / "trials")}
    path.write_text(yaml.safe_dump(data))
    board = Dashboard(load_config(path), with_viewer=False, environ={})
    board.start()
    with TestClient(create_app(board)) as test_client:
        yield test_client
    board.stop()


def test_subjects_by_role(client: TestClient, tmp_path: Path) -> None:
    assert client.get("/api/subjects").status_code == 401
    assert client.get("/api/subjects", headers=VIEW).json() == []
    body = {"id": "S01", "side": "left", "height_m": 1.7, "mass_kg": 70}
    refused = client.post("/api/subjects", json=body, headers=VIEW)
    assert refused.status_code == 403 and "needs operator" in refused.json()["detail"]
    assert client.post("/api/subjects", json=body, headers=OP).status_code == 201
    again = client.post("/api/subjects", json=body, headers=OP)
    assert again.status_code == 409 and "already exists" in again.json()["detail"]
    bad = client.post("/api/subjects", json={**body, "id": "Jane Doe"}, headers=OP)
    assert bad.status_code == 422 and "id" in bad.json()["detail"]
    bad = client.post("/api/subjects", json={**body, "id": "S02", "height_m": 4}, headers=OP)
    assert bad.status_code == 422 and "height_m" in bad.json()["detail"]
    listed = client.get("/api/subjects", headers=VIEW).json()
    assert [(s["id"], s["side"], s["trials"]) for s in listed] == [("S01", "left", 0)]
    history = client.get("/api/subjects/S01", headers=VIEW).json()
    assert history["trials"] == [] and history["sessions"] == []
    assert client.get("/api/subjects/S99", headers=VIEW).status_code == 404
    db = TrialDatabase.open("", tmp_path / "trials")  # the recorder's database, beside the trials
    assert [s.id for s in db.subjects()] == ["S01"]
    db.close()


def test_compare_and_study_refusals(client: TestClient) -> None:
    assert client.get("/api/compare?ids=a", headers=VIEW).status_code == 422
    missing = client.get("/api/compare?ids=a,b", headers=VIEW)
    assert missing.status_code == 404 and "no trial 'a'" in missing.json()["detail"]
    none = client.get("/api/study", headers=VIEW)
    assert none.status_code == 404 and "PROSTHESIS_STUDY_DIR" in none.json()["detail"]
    assert client.post("/api/study/unblind", headers=VIEW).status_code == 403


def test_steps_follow_the_loop(client: TestClient, telemetry_name: str) -> None:
    with SyntheticLoop(telemetry_name, rate_hz=500):
        body = wait_for(lambda: (b := client.get("/api/steps", headers=VIEW).json())["count"] >= 3
                        and b, timeout_s=30.0, period_s=0.1)
    for step in body["steps"]:
        assert step["cadence_steps_min"] == pytest.approx(120.0, abs=0.5)  # 1 s strides
        assert step["knee_rmse_stance_rad"] == pytest.approx(0.02, abs=1e-9)
    later = client.get(f"/api/steps?since={body['steps'][-1]['step']}", headers=VIEW).json()
    assert all(s["step"] > body["steps"][-1]["step"] for s in later["steps"])
