"""A telemetry client that never reads (red team, session 22: held).

The loop is another process and never waits on the dashboard, so backpressure cannot reach
it by construction; what is left to show is that the dashboard holds a bounded amount for
such a client and keeps serving everyone else. A real uvicorn server on 127.0.0.1, a raw
TCP client with a small receive buffer that completes the WebSocket handshake and then
reads nothing, the synthetic loop publishing real rings. Conditions, not times: the stuck
connection's transport must be paused (uvicorn's flow control engaged) with at most a
bounded buffer, while a second client still gets frames and an e-stop is answered.
"""

from __future__ import annotations

import base64
import os
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from dashboard.api import create_app
from dashboard.server import Dashboard
from framework.config.loader import load_config
from tests.dashboard.conftest import OP, live, write_config
from tests.dashboard.synthetic import SyntheticLoop
from tests.dashboard.test_security import Served
from tests.waiting import DEFAULT_TIMEOUT_S, wait_until

pytestmark = pytest.mark.slow  # the kernel's socket buffers take 10-30 s of frames to fill

#: what the stuck client may cost the server: uvicorn pauses at its transport's high-water
#: mark (64 KiB) and a send in flight adds one frame (a full tick record is a few KiB)
BOUND_BYTES = 1 << 20


@pytest.fixture
def fast_dash(tmp_path: Path, telemetry_name: str) -> Iterator[Dashboard]:
    """Frames at the highest publish rate, so the kernel's socket buffers fill in seconds."""
    board = Dashboard(load_config(write_config(tmp_path / "trial.yaml", telemetry_name, publish_hz=60.0)),
                      with_viewer=False, environ={})
    board.start()
    yield board
    board.stop()


@pytest.fixture
def server(fast_dash: Dashboard) -> Iterator[Served]:
    with Served(fast_dash) as running:
        yield running


def _stuck_client(port: int) -> socket.socket:
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # fills after a few frames
    sock.settimeout(DEFAULT_TIMEOUT_S)
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET /ws/telemetry?format=json HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                  f"Authorization: {OP['Authorization']}\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock  # from here on it reads nothing


def _ws_protocols(served: Served) -> list[Any]:
    return [p for p in served.server.server_state.connections if hasattr(p, "writable")]


def test_a_client_that_never_reads_costs_a_bounded_buffer_and_nothing_else(
        server: Served, fast_dash: Dashboard, loop: SyntheticLoop) -> None:
    dash = fast_dash
    stuck = _stuck_client(server.port)
    try:
        def paused() -> bool:
            protocols = _ws_protocols(server)
            return bool(protocols) and all(not p.writable.is_set() for p in protocols)

        wait_until(paused, 4 * DEFAULT_TIMEOUT_S, what="the stuck client's transport paused by flow control")
        (protocol,) = _ws_protocols(server)
        first = dash.hub.frame.number if dash.hub.frame is not None else 0
        wait_until(lambda: dash.hub.frame is not None and dash.hub.frame.number > first + 50,
                   what="50 more frames published while it is stuck")
        assert protocol.transport.get_write_buffer_size() <= BOUND_BYTES
        # everyone else is served: another stream gets frames, an e-stop is answered by the loop
        with TestClient(create_app(dash)) as client:
            live(client)
            with client.websocket_connect("/ws/telemetry?format=json", headers=dict(OP)) as ws:
                assert ws.receive_json()["type"] == "hello"
                assert ws.receive_json()["type"] == "frame"
        resp = httpx.post(f"{server.base}/api/estop?wait_s=5", headers=dict(OP), timeout=DEFAULT_TIMEOUT_S)
        assert resp.status_code == 202 and resp.json()["status"] in ("applied", "sent")
        wait_until(lambda: loop.estop, what="the synthetic loop e-stopped")
        assert protocol.transport.get_write_buffer_size() <= BOUND_BYTES
    finally:
        stuck.close()
