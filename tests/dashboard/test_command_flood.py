"""Requests that wait for a full command queue must not hold the e-stop (red team, session 22).

Found: the API sent every command from its asyncio event loop, and ``MailboxClient.send``
retries a full queue (50 ms by default) with ``time.sleep``: while one request waited, the
whole server stood still, so any role's flood of marks (viewer may mark) held every e-stop
request behind it, each mark up to 50 ms. Now a command to the queue is sent from a worker
thread and the e-stop (its own socket) straight from the event loop.

Shown by order, not by time: the queue's retry is raised to the tests' deadline, so a mark
waits for it until the test drains the queue; the e-stop must be answered (and be in the
loop's e-stop socket) while that mark is still waiting.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from dashboard.server import Dashboard
from framework.config.loader import load_config
from framework.telemetry import MailboxClient, MailboxError, MailboxServer
from framework.telemetry.commands import Estop, Mark
from tests.dashboard.conftest import OP, VIEW, write_config
from tests.dashboard.test_security import Served
from tests.waiting import DEFAULT_TIMEOUT_S, wait_until


@pytest.fixture
def stuck_loop(telemetry_name: str) -> Iterator[MailboxServer]:
    """The loop's mailbox, not drained (a loop stalled, or slower than the flood)."""
    server = MailboxServer(telemetry_name)
    yield server
    server.close()


def test_an_estop_is_not_held_behind_requests_waiting_for_a_full_queue(
        tmp_path: Path, telemetry_name: str, stuck_loop: MailboxServer) -> None:
    config = load_config(write_config(tmp_path / "trial.yaml", telemetry_name))
    dash = Dashboard(config, with_viewer=False, environ={})
    mailbox = dash.commands._mailbox
    mailbox.retry_s = DEFAULT_TIMEOUT_S  # a mark waits for room until we drain
    entered = threading.Event()
    real_send = mailbox.send

    def send(cmd: str, who: str = "unknown", **args: object) -> str:  # the real send, observed
        if cmd == "mark":
            entered.set()
        return real_send(cmd, who=who, **args)

    mailbox.send = send  # type: ignore[method-assign]
    filler = MailboxClient(telemetry_name, retry_s=0.0)
    while True:
        try:
            filler.send("mark", who="flood", note="fill")
        except MailboxError:
            break  # the kernel's queue is full
    marks: list[httpx.Response] = []
    with Served(dash) as served:
        def mark() -> None:
            marks.append(httpx.post(f"{served.base}/api/trial/mark", json={"note": "waits"}, headers=dict(VIEW),
                                    timeout=2 * DEFAULT_TIMEOUT_S))

        waiting = threading.Thread(target=mark)
        waiting.start()
        try:
            wait_until(entered.is_set)  # the mark is in the server, waiting for room in the queue
            resp = httpx.post(f"{served.base}/api/estop", headers=dict(OP), timeout=2 * DEFAULT_TIMEOUT_S)
            assert resp.status_code == 202, resp.text
            assert waiting.is_alive() and marks == []  # before: answered only after the mark gave up
            received = wait_until(lambda: stuck_loop._drain(stuck_loop._estop, 64, True))
            assert [type(c) for c in received] == [Estop] and received[0].id == resp.json()["id"]
        finally:
            drained: list[object] = []

            def all_in() -> bool:  # room for the mark: it is sent and its request returns
                drained.extend(stuck_loop._drain(stuck_loop._sock, 64, False))
                return not waiting.is_alive()

            wait_until(all_in)
            waiting.join()
    dash.stop()
    filler.close()
    assert marks[0].status_code == 202
    assert any(isinstance(c, Mark) and c.note == "waits" for c in drained)
