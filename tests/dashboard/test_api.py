"""REST API: every endpoint x role, bad input, answers from a real mailbox/ring."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from dashboard.api import create_app
from dashboard.server import Dashboard
from framework.config.loader import load_config
from tests.dashboard.conftest import (
    OP,
    VIEW,
    VIEWER_PASSWORD,
    answered,
    live,
    wait_for,
    write_config,
)
from tests.dashboard.synthetic import SyntheticLoop

# (method, path, json body, least role)
ENDPOINTS: list[tuple[str, str, dict[str, Any] | None, str]] = [
    ("GET", "/api/state", None, "viewer"),
    ("GET", "/api/events", None, "viewer"),
    ("GET", "/api/controllers", None, "viewer"),
    ("GET", "/api/whoami", None, "viewer"),
    ("GET", "/openapi.json", None, "viewer"),
    ("POST", "/api/estop", None, "viewer"),
    ("POST", "/api/trial/mark", {"note": "heel strike looked late"}, "viewer"),
    ("POST", "/api/estop/reset", None, "operator"),
    ("POST", "/api/controllers/knee", {"type": "zero_torque"}, "operator"),
    ("POST", "/api/controllers/knee/params", {"params": {"kp_nm_rad": 50.0}}, "operator"),
    ("POST", "/api/trial/start", None, "operator"),
    ("POST", "/api/trial/stop", None, "operator"),
    ("PUT", "/api/trial/meta", {"subject": "S07"}, "operator"),
]
OPERATOR_ONLY = [e for e in ENDPOINTS if e[3] == "operator"]


def call(client: TestClient, method: str, path: str, body: dict[str, Any] | None,
         headers: dict[str, str] | None = None) -> Any:
    return client.request(method, path, json=body, headers=headers or {})


@pytest.fixture(scope="module")
def shared_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """One app for the credential checks (they need no loop and change nothing)."""
    path = write_config(tmp_path_factory.mktemp("auth") / "trial.yaml", f"auth{uuid.uuid4().hex[:8]}")
    board = Dashboard(load_config(path), with_viewer=False, environ={})
    with TestClient(create_app(board)) as test_client:
        yield test_client
    board.stop()


@pytest.mark.parametrize(("method", "path", "body", "role"), ENDPOINTS)
def test_no_credentials_is_401(shared_client: TestClient, method: str, path: str,
                               body: dict[str, Any] | None, role: str) -> None:
    resp = call(shared_client, method, path, body)
    assert resp.status_code == 401
    assert "authentication required" in resp.json()["detail"]
    assert resp.headers["www-authenticate"] == "Bearer"


@pytest.mark.parametrize(("method", "path", "body", "role"), ENDPOINTS)
def test_wrong_token_is_401(shared_client: TestClient, method: str, path: str,
                            body: dict[str, Any] | None, role: str) -> None:
    resp = call(shared_client, method, path, body, {"Authorization": "Bearer not-a-token"})
    assert resp.status_code == 401
    assert resp.json()["detail"] == "invalid bearer token"


@pytest.mark.parametrize(("method", "path", "body", "role"), OPERATOR_ONLY)
def test_viewer_refused_operator_actions(client: TestClient, loop: SyntheticLoop, method: str,
                                         path: str, body: dict[str, Any] | None, role: str) -> None:
    live(client)
    resp = call(client, method, path, body, VIEW)
    assert resp.status_code == 403
    assert resp.json()["detail"] == "viewer 'victor' may not do this: needs operator"
    assert loop.commands_seen == []  # nothing reached the loop


@pytest.mark.parametrize(("method", "path", "body", "role"), ENDPOINTS)
def test_allowed_roles_succeed(client: TestClient, loop: SyntheticLoop, method: str, path: str,
                               body: dict[str, Any] | None, role: str) -> None:
    live(client)
    headers = VIEW if role == "viewer" else OP
    resp = call(client, method, path + ("?wait_s=5" if method != "GET" else ""), body, headers)
    assert resp.status_code == (200 if method == "GET" else 202), resp.text
    if method != "GET":
        answer = answered(client, resp)
        assert answer["status"] in ("applied", "rejected")
        assert len(loop.commands_seen) == 1
        assert loop.commands_seen[0][1] == ("victor" if role == "viewer" else "olivia")


def test_operator_swap_applied_and_shown(client: TestClient, loop: SyntheticLoop) -> None:
    state = live(client)
    assert state["controllers"]["knee"]["type"] == "joint_pd"
    resp = client.post("/api/controllers/knee?wait_s=5", json={"type": "zero_torque"}, headers=OP)
    assert resp.status_code == 202
    answer = answered(client, resp)
    assert answer["status"] == "applied" and answer["args"] == {"slot": "knee", "type": "zero_torque"}
    assert loop.active["knee"] == 1
    shown = wait_for(lambda: client.get("/api/state", headers=VIEW).json()["controllers"]["knee"]
                     ["type"] == "zero_torque")
    assert shown
    events = client.get("/api/events", headers=VIEW).json()
    applied = [e for e in events if e["kind"] == "command_applied" and answer["id"] in e["detail"]]
    assert len(applied) == 1 and applied[0]["source"] == "operator:olivia"
    status = client.get(f"/api/commands/{answer['id']}", headers=VIEW).json()
    assert status["status"] == "applied" and status["answered_tick"] == applied[0]["tick_seq"]


def test_estop_zeroes_commanded_torque(client: TestClient, dash: Dashboard, loop: SyntheticLoop) -> None:
    live(client)
    resp = client.post("/api/estop?wait_s=5", headers=VIEW)
    assert answered(client, resp)["status"] == "applied"
    tick = wait_for(lambda: (t := dash.source.frame.tick) is not None and int(t["estop"]) and t)
    assert np.all(tick["torque_cmd_nm"] == 0.0)
    assert np.any(tick["torque_ctrl_nm"] != 0.0)  # the controller still asks; safety zeroes
    reset = answered(client, client.post("/api/estop/reset?wait_s=5", headers=OP))
    assert reset["status"] == "applied" and loop.estop is False
    again = answered(client, client.post("/api/estop/reset?wait_s=5", headers=OP))
    assert again["status"] == "rejected" and "not e-stopped" in again["detail"]


def test_trial_cycle_mark_and_meta(client: TestClient, loop: SyntheticLoop) -> None:
    live(client)
    assert answered(client, client.post("/api/trial/start?wait_s=5", headers=OP))["status"] == "applied"
    assert wait_for(lambda: client.get("/api/state", headers=VIEW).json()["trial"]["active"])
    mark = client.post("/api/trial/mark?wait_s=5", json={"note": "stumble at 12 s"}, headers=VIEW)
    assert answered(client, mark)["status"] == "applied"
    assert ("mark", "victor", {"note": "stumble at 12 s"}) in loop.commands_seen
    meta = answered(client, client.put("/api/trial/meta?wait_s=5", json={"subject": "S07", "site": "lab B"},
                                       headers=OP))
    assert meta["status"] == "applied"
    shown = wait_for(lambda: client.get("/api/state", headers=VIEW).json()["trial"]["meta"])
    assert shown["subject"] == "S07" and shown["site"] == "lab B"
    assert answered(client, client.post("/api/trial/stop?wait_s=5", headers=OP))["status"] == "applied"
    second = answered(client, client.post("/api/trial/stop?wait_s=5", headers=OP))
    assert second["status"] == "rejected" and "no trial running" in second["detail"]


def test_gain_change_within_bounds(client: TestClient, loop: SyntheticLoop) -> None:
    live(client)
    ctrls = {s["slot"]: s for s in client.get("/api/controllers", headers=VIEW).json()}
    knee_pd = next(c for c in ctrls["knee"]["candidates"] if c["type"] == "joint_pd")
    kp = next(t for t in knee_pd["tunables"] if t["name"] == "kp_nm_rad")
    assert kp["minimum"] == 0.0 and kp["maximum"] == 2000.0
    assert knee_pd["params"]["kp_nm_rad"] == 40.0
    resp = client.post("/api/controllers/knee/params?wait_s=5", json={"params": {"kp_nm_rad": 55.0}},
                       headers=OP)
    assert answered(client, resp)["status"] == "applied"
    assert loop.params["knee"] == {"kp_nm_rad": 55.0}
    after = {s["slot"]: s for s in client.get("/api/controllers", headers=VIEW).json()}
    knee_pd = next(c for c in after["knee"]["candidates"] if c["type"] == "joint_pd")
    assert knee_pd["params"]["kp_nm_rad"] == 55.0


@pytest.mark.parametrize(("path", "body", "needle"), [
    ("/api/controllers/knee", {"type": "id_clf_qp"}, "not configured for slot 'knee' (allowed: joint_pd, zero_torque)"),
    ("/api/controllers/hip", {"type": "zero_torque"}, "unknown controller slot 'hip' (configured: ankle, knee)"),
    ("/api/controllers/knee", {"type": ""}, "type: String should have at least 1 character"),
    ("/api/controllers/knee", {"type": "joint_pd", "extra": 1}, "extra: Extra inputs are not permitted"),
    ("/api/controllers/knee", {}, "type: Field required"),
    ("/api/controllers/knee/params", {"params": {"kp_nm_rad": 5000.0}}, "params.kp_nm_rad: Input should be less than or equal to 2000"),
    ("/api/controllers/knee/params", {"params": {"kd_nm_s_rad": -1.0}}, "params.kd_nm_s_rad: Input should be greater than or equal to 0"),
    ("/api/controllers/knee/params", {"params": {"setpoint_rad": 0.1}}, "setpoint_rad not live-tunable"),
    ("/api/controllers/knee/params", {"params": {}}, "params: Dictionary should have at least 1 item"),
    ("/api/controllers/knee/params", {"params": {"kp_nm_rad": "stiff"}}, "params.kp_nm_rad: Input should be a valid number"),
    ("/api/controllers/hip/params", {"params": {"kp_nm_rad": 1.0}}, "unknown controller slot 'hip'"),
    ("/api/trial/mark", {"note": ""}, "note: String should have at least 1 character"),
    ("/api/trial/mark", {"note": "x" * 161}, "note: String should have at most 160 characters"),
    ("/api/trial/mark", {"note": "bad\nline"}, "note: String should match pattern"),
    ("/api/estop?wait_s=9", None, "query.wait_s: Input should be less than or equal to 5"),
    ("/api/estop?wait_s=soon", None, "query.wait_s: Input should be a valid number"),
])
def test_bad_input_is_422(client: TestClient, loop: SyntheticLoop, path: str,
                          body: dict[str, Any] | None, needle: str) -> None:
    live(client)
    resp = client.post(path, json=body, headers=OP)
    assert resp.status_code == 422, resp.text
    assert needle in resp.json()["detail"]
    assert loop.commands_seen == []


def test_bad_meta_and_non_json_are_422(client: TestClient) -> None:
    empty = client.put("/api/trial/meta", json={}, headers=OP)
    assert empty.status_code == 422 and "at least one of subject" in empty.json()["detail"]
    unknown = client.put("/api/trial/meta", json={"age": 40}, headers=OP)
    assert unknown.status_code == 422 and "age: Extra inputs are not permitted" in unknown.json()["detail"]
    raw = client.post("/api/trial/mark", content=b"{not json", headers={**OP, "Content-Type": "application/json"})
    assert raw.status_code == 422 and "JSON decode error" in raw.json()["detail"]


def test_commands_without_loop_are_409(client: TestClient) -> None:
    resp = client.post("/api/estop", headers=VIEW)
    assert resp.status_code == 409
    assert resp.json()["detail"].startswith("control loop not reachable: no control loop listening")
    state = client.get("/api/state", headers=VIEW).json()
    assert state["loop"]["status"] == "waiting" and state["tick"] is None


def test_password_login_session_and_logout(client: TestClient) -> None:
    bad = client.post("/api/login", json={"username": "victor", "password": "wrong"})
    assert bad.status_code == 401 and bad.json()["detail"] == "wrong credentials"
    nobody = client.post("/api/login", json={"username": "mallory", "password": VIEWER_PASSWORD})
    assert nobody.status_code == 401
    ok = client.post("/api/login", json={"username": "victor", "password": VIEWER_PASSWORD})
    assert ok.status_code == 200 and ok.json()["role"] == "viewer"
    assert "pc_session" in ok.cookies and "session" not in ok.json()  # cookie only
    sid = ok.cookies["pc_session"]
    assert client.get("/api/whoami").json() == {"name": "victor", "role": "viewer"}
    refused = client.post("/api/trial/start")
    assert refused.status_code == 403  # the cookie carries the viewer role, not more
    assert client.post("/api/logout").status_code == 204
    client.cookies.set("pc_session", sid)
    after = client.get("/api/whoami")
    assert after.status_code == 401 and "session expired or unknown" in after.json()["detail"]


def test_token_login_and_malformed_login(client: TestClient) -> None:
    both = client.post("/api/login", json={"token": "x", "username": "victor", "password": "p"})
    assert both.status_code == 422 and "either 'token'" in both.json()["detail"]
    half = client.post("/api/login", json={"username": "victor"})
    assert half.status_code == 422
    ok = client.post("/api/login", json={"token": OP["Authorization"][7:]})
    assert ok.json() == {"name": "olivia", "role": "operator"}


def test_pages_need_a_session(client: TestClient) -> None:
    page = client.get("/", follow_redirects=False)
    assert page.status_code == 303 and page.headers["location"] == "/login"
    assert client.get("/login").status_code == 200
    viewer = client.get("/viewer/")
    assert viewer.status_code == 401
    client.post("/api/login", json={"token": OP["Authorization"][7:]})
    index = client.get("/")
    assert index.status_code == 200 and 'id="estop"' in index.text
    disabled = client.get("/viewer/")  # this app was built without the viser view
    assert disabled.status_code == 404 and "disabled" in disabled.json()["detail"]


def test_openapi_documents_errors(client: TestClient) -> None:
    schema = client.get("/openapi.json", headers=VIEW).json()
    swap = schema["paths"]["/api/controllers/{slot}"]["post"]
    assert {"202", "401", "403", "409", "422"} <= set(swap["responses"])
    estop = schema["paths"]["/api/estop"]["post"]
    assert "403" not in estop["responses"] and "401" in estop["responses"]
    assert "HTTPBearer" in schema["components"]["securitySchemes"]
