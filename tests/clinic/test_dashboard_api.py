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


@pytest.fixture
def blinded_client(tmp_path: Path, telemetry_name: str) -> Iterator[TestClient]:
    path = write_config(tmp_path / "trial.yaml", telemetry_name)
    data = yaml.safe_load(path.read_text())
    data["recording"] = {"dir": str(tmp_path / "trials")}
    data["trial"] = {"study_id": "abc-1", "study_block": 2, "study_code": "B"}
    path.write_text(yaml.safe_dump(data))
    board = Dashboard(load_config(path), with_viewer=False, environ={})
    board.start()
    with TestClient(create_app(board)) as test_client:
        yield test_client
    board.stop()


def test_a_blinded_block_never_names_its_controller_on_the_dashboard(
        blinded_client: TestClient, telemetry_name: str) -> None:
    secret = ("joint_pd", "zero_torque")  # the knee slot's configured controllers
    client = blinded_client
    before = client.get("/api/controllers", headers=VIEW).json()  # before the loop is there
    knee = next(s for s in before if s["slot"] == "knee")
    assert knee["active"] == "blinded:B" and knee["candidates"] == []
    with SyntheticLoop(telemetry_name, rate_hz=500) as loop:
        wait_for(lambda: client.get("/api/state", headers=VIEW).json()["tick"] is not None, timeout_s=30.0)
        # an event text naming the controller, as a fallback or swap event does
        loop.event(0.5, "fallback", "knee: joint_pd -> fallback (stale insole)", "loop")
        state = wait_for(lambda: (b := client.get("/api/state", headers=VIEW).json())
                         and any(e["kind"] == "fallback" for e in b["events"]) and b, timeout_s=30.0)
        assert state["controllers"]["knee"]["type"] == "blinded:B"
        event = next(e for e in state["events"] if e["kind"] == "fallback")
        assert event["detail"] == "knee: blinded:B -> fallback (stale insole)"
        body = client.get("/api/controllers", headers=VIEW).text + client.get("/api/state", headers=VIEW).text
        knee_part = body.replace("ankle", "")  # the ankle slot keeps its (unblinded) joint_pd
        assert "zero_torque" not in knee_part
        for path, payload in (("/api/controllers/knee", {"type": "zero_torque"}),
                              ("/api/controllers/knee/params", {"params": {"kp_nm_rad": 1.0}})):
            refused = client.post(path, json=payload, headers=OP)
            assert refused.status_code == 409 and "blinded study block (code B)" in refused.json()["detail"]
        assert not any(c[0] in ("swap", "set_params") for c in loop.commands_seen)
        ankle = client.post("/api/controllers/ankle/params", json={"params": {"kp_nm_rad": 50.0}}, headers=OP)
        assert ankle.status_code == 202  # only the hidden slot is fixed
    assert all(name not in knee["active"] for name in secret)
