"""Request bodies are bounded before anything reads them, and so are comparisons in flight
(red team, session 22).

Found: FastAPI reads and parses a request's body before the route's dependencies run, so
before authentication: anyone who reached the port could make the dashboard (the process that
serves the e-stop button) buffer and parse a body of any size. Now the guard refuses a body
over ``MAX_BODY_BYTES`` with 413: from its ``Content-Length`` before a byte of it is read, or
while reading a chunked one. A real uvicorn server on 127.0.0.1, raw sockets and httpx.
"""

from __future__ import annotations

import contextlib
import json
import socket
from collections.abc import Iterator

import httpx
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from dashboard import api
from dashboard.api import create_app
from dashboard.guard import MAX_BODY_BYTES
from dashboard.server import Dashboard
from tests.dashboard.conftest import OP, VIEW
from tests.dashboard.test_security import Served
from tests.waiting import DEFAULT_TIMEOUT_S, wait_until


@pytest.fixture
def server(dash: Dashboard) -> Iterator[Served]:
    with Served(dash) as running:
        yield running


def _response_head(sock: socket.socket) -> bytes:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(4096)
        if not chunk:
            break
        data += chunk
    return data


def test_a_declared_huge_body_is_413_before_it_is_sent_and_without_credentials(server: Served) -> None:
    with socket.create_connection(("127.0.0.1", server.port), timeout=DEFAULT_TIMEOUT_S) as sock:
        # headers only: the body is never sent; before, the server waited to read 1 GB of it
        sock.sendall(b"POST /api/trial/mark HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                     b"Content-Length: 1000000000\r\n\r\n")
        head = _response_head(sock)
    assert head.startswith(b"HTTP/1.1 413"), head[:200]
    body = head.split(b"\r\n\r\n", 1)[1]
    assert f"larger than {MAX_BODY_BYTES} bytes".encode() in body or body == b""  # the detail may follow


def test_a_chunked_body_over_the_bound_is_413(server: Served) -> None:
    def chunks() -> Iterator[bytes]:
        yield b'{"note": "'
        for _ in range(MAX_BODY_BYTES // 1024 + 2):
            yield b"x" * 1024
        yield b'"}'

    resp = httpx.post(f"{server.base}/api/trial/mark", content=chunks(),
                      headers={**OP, "Content-Type": "application/json"}, timeout=DEFAULT_TIMEOUT_S)
    assert resp.status_code == 413  # before: the whole body read, then 422 from the model
    assert f"larger than {MAX_BODY_BYTES} bytes" in resp.json()["detail"]


def test_a_body_within_the_bound_still_reaches_its_route(server: Served) -> None:
    note = "y" * 100
    resp = httpx.post(f"{server.base}/api/trial/mark", content=json.dumps({"note": note}).encode(),
                      headers={**OP, "Content-Type": "application/json"}, timeout=DEFAULT_TIMEOUT_S)
    assert resp.status_code == 409  # the route ran: no loop is listening in this test
    assert "control loop" in resp.json()["detail"]


def test_comparisons_in_flight_are_bounded_and_their_places_come_back(dash: Dashboard) -> None:
    from dashboard.clinic import COMPARE_CONCURRENCY

    with TestClient(create_app(dash)) as client:
        places = client.app.state.clinic.comparisons  # type: ignore[attr-defined]
        for _ in range(COMPARE_CONCURRENCY):  # as many comparisons as allowed are being computed
            assert places.acquire(blocking=False)
        busy = client.get("/api/compare?ids=a,b", headers=VIEW)
        # before: every request read its trials into memory at once, however many came
        assert busy.status_code == 503 and busy.headers["retry-after"] == "1"
        assert f"{COMPARE_CONCURRENCY} comparisons are being computed" in busy.json()["detail"]
        places.release()
        ran = client.get("/api/compare?ids=a,b", headers=VIEW)
        assert ran.status_code == 404 and "no trial 'a'" in ran.json()["detail"]  # the route ran
        assert places.acquire(blocking=False)  # its place came back (an error inside included)
        for _ in range(COMPARE_CONCURRENCY):
            places.release()


def test_telemetry_streams_are_bounded_and_a_closed_one_frees_its_place(
        dash: Dashboard, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(api, "MAX_STREAMS", 3)  # the bound is 32; three show it as well
    with TestClient(create_app(dash)) as client, contextlib.ExitStack() as open_streams:
        streams = [open_streams.enter_context(client.websocket_connect("/ws/telemetry?format=json",
                                                                       headers=dict(OP))) for _ in range(3)]
        for ws in streams:
            assert ws.receive_json()["type"] == "hello"
        with client.websocket_connect("/ws/telemetry", headers=dict(OP)) as extra, \
                pytest.raises(WebSocketDisconnect) as info:
            extra.receive_bytes()  # before: a fourth (and a thousandth) stream was served
        assert info.value.code == 4429 and "3 telemetry streams are open" in str(info.value.reason)
        streams[0].close()

        def place_free() -> bool:  # a refused stream raises on its first receive: try again
            try:
                with client.websocket_connect("/ws/telemetry?format=json", headers=dict(OP)) as again:
                    return bool(again.receive_json()["type"] == "hello")
            except WebSocketDisconnect:
                return False

        assert wait_until(place_free)
