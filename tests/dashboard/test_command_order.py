"""Queued commands have a sender of their own, in order (red team, session 23).

Found: the API sent each queued command (reset, swap, gains, marks) from the event loop's
default thread pool (``asyncio.to_thread``), which it shared with the waits for a command's
answer (up to 5 s each), password checks, clinic reads and the viser relay. The pool has
``min(32, cpus + 4)`` threads: 6 on this 2-core machine. So six viewers waiting for their
marks' answers held an operator's reset back until a wait ended; and two requests racing for
room in a full queue reached the mailbox in either order. Now the command path has its own
single-thread sender, first in first out from where the request was accepted, and a wait for
an answer holds no thread at all.

Real parts: the app on a real uvicorn server, the real ``MailboxClient`` and a real
``MailboxServer`` socket (the synthetic loop's), drained by the test. Shown by order, not by
time: everything that blocks is released by a condition the test sets.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from dashboard.server import Dashboard
from framework.config.loader import load_config
from framework.telemetry import MailboxClient, MailboxError
from framework.telemetry.commands import Command, Mark, Reset, SetParams, command_name
from tests.dashboard.conftest import OP, VIEW, write_config
from tests.dashboard.synthetic import SyntheticLoop
from tests.dashboard.test_security import Served
from tests.waiting import DEFAULT_TIMEOUT_S, wait_until

#: the size of asyncio's default executor (Python 3.11-3.12: os.cpu_count; the pool a
#: ``to_thread`` call runs in)
POOL = min(32, (os.cpu_count() or 1) + 4)


@pytest.fixture
def synthetic(telemetry_name: str) -> Iterator[SyntheticLoop]:
    """The loop's ring and mailbox, stepped by the test only (never answers on its own)."""
    loop = SyntheticLoop(telemetry_name)
    loop.run_ticks(1)
    yield loop
    loop.stop()


@pytest.fixture
def served(tmp_path: Path, telemetry_name: str, synthetic: SyntheticLoop) -> Iterator[Served]:
    dash = Dashboard(load_config(write_config(tmp_path / "trial.yaml", telemetry_name)),
                     with_viewer=False, environ={})
    dash.start()
    with Served(dash) as running:
        def live() -> bool:
            state = httpx.get(f"{running.base}/api/state", headers=dict(OP), timeout=DEFAULT_TIMEOUT_S).json()
            return bool(state["loop"]["status"] == "live")
        wait_until(live)
        yield running
    dash.stop()


class Drained:
    """What reached the loop's command socket, in arrival order (drained by the test)."""

    def __init__(self, loop: SyntheticLoop) -> None:
        self.loop = loop
        self.commands: list[Command] = []

    def __call__(self) -> list[Command]:
        self.commands.extend(self.loop.mailbox.poll())
        return self.commands

    def of(self, kind: type) -> list[Any]:
        return [c for c in self() if isinstance(c, kind)]


def answer(loop: SyntheticLoop, commands: list[Command]) -> None:
    """Answer as the loop does (``command_applied`` naming the id) and publish a tick."""
    for cmd in commands:
        loop.event(loop.seq / loop.rate_hz, "command_applied", f"{cmd.id} {command_name(cmd)}",
                   f"operator:{cmd.who}"[:32], ref=cmd.id)
    loop.run_ticks(1)


def in_threads(n: int, request: Any) -> tuple[list[threading.Thread], list[httpx.Response]]:
    responses: list[httpx.Response] = []
    threads = [threading.Thread(target=lambda i=i: responses.append(request(i))) for i in range(n)]
    for thread in threads:
        thread.start()
    return threads, responses


def test_viewers_waiting_for_answers_do_not_hold_back_a_reset(served: Served, synthetic: SyntheticLoop) -> None:
    drained = Drained(synthetic)
    waiting = POOL + 2  # more waits than the shared pool has threads

    def mark(i: int) -> httpx.Response:
        return httpx.post(f"{served.base}/api/trial/mark?wait_s=5", json={"note": f"m{i}"}, headers=dict(VIEW),
                          timeout=2 * DEFAULT_TIMEOUT_S)

    threads, marks = in_threads(waiting, mark)
    try:
        wait_until(lambda: len(drained.of(Mark)) == waiting)  # all sent; each request waits for its answer
        reset = httpx.post(f"{served.base}/api/estop/reset", headers=dict(OP), timeout=2 * DEFAULT_TIMEOUT_S)
        assert reset.status_code == 202, reset.text
        got = wait_until(lambda: drained.of(Reset))
        assert got[0].id == reset.json()["id"]
        # before: the reset was sent only when one of the waits timed out (5 s), answering
        # that mark "sent"; now every mark is still waiting for its answer
        assert marks == [] and all(t.is_alive() for t in threads)
    finally:
        answer(synthetic, drained.of(Mark))  # the release: the loop answers
        for thread in threads:
            thread.join(timeout=2 * DEFAULT_TIMEOUT_S)
    assert sorted(r.json()["status"] for r in marks) == ["applied"] * waiting  # answered, not timed out


def test_a_command_reaches_the_mailbox_with_the_shared_pool_saturated(
        served: Served, synthetic: SyntheticLoop) -> None:
    """The shared pool's every thread blocked (what a few clinic reads, relay fetches or
    password checks do to it): an operator's reset is still sent."""
    loop = served.server.servers[0].get_loop()
    release = threading.Event()
    started = threading.Semaphore(0)

    def blocked() -> None:  # one of the pool's threads, until the test lets go
        started.release()
        release.wait(4 * DEFAULT_TIMEOUT_S)  # a bound on a hang only: the test sets it

    def saturate() -> None:
        for _ in range(POOL):
            loop.run_in_executor(None, blocked)

    loop.call_soon_threadsafe(saturate)
    drained = Drained(synthetic)
    try:
        for _ in range(POOL):
            assert started.acquire(timeout=DEFAULT_TIMEOUT_S)  # every thread of the pool is taken
        threads, resets = in_threads(1, lambda _: httpx.post(f"{served.base}/api/estop/reset", headers=dict(OP),
                                                             timeout=4 * DEFAULT_TIMEOUT_S))
        # before: the reset's send waited in the pool's queue until a thread came free
        got = wait_until(lambda: drained.of(Reset))
        assert not release.is_set()
        threads[0].join(timeout=2 * DEFAULT_TIMEOUT_S)
        assert resets[0].status_code == 202 and got[0].id == resets[0].json()["id"]
    finally:
        release.set()


def test_concurrent_commands_reach_the_mailbox_in_the_order_they_were_accepted(
        served: Served, synthetic: SyntheticLoop, telemetry_name: str) -> None:
    n = 8
    commands = served.dash.commands
    commands._mailbox.retry_s = DEFAULT_TIMEOUT_S  # a send waits for room until the test drains
    accepted: list[float] = []
    real_validate = commands.validate_params

    def validate(slot: str, type_name: str, params: dict[str, Any]) -> dict[str, Any]:  # observed
        result = real_validate(slot, type_name, params)
        accepted.append(float(params["kp_nm_rad"]))  # on the event loop, right before the send is queued
        return result

    commands.validate_params = validate  # type: ignore[method-assign]
    filler = MailboxClient(telemetry_name, retry_s=0.0)
    while True:
        try:
            filler.send("mark", who="flood", note="fill")
        except MailboxError:
            break  # the kernel's queue is full: every send below waits for room
    drained = Drained(synthetic)

    def gains(i: int) -> httpx.Response:
        return httpx.post(f"{served.base}/api/controllers/knee/params", json={"params": {"kp_nm_rad": 100.0 + i}},
                          headers=dict(OP), timeout=2 * DEFAULT_TIMEOUT_S)

    threads, responses = in_threads(n, gains)
    try:
        wait_until(lambda: len(accepted) == n)  # all accepted by the server, none sent yet
        assert responses == []
    finally:
        arrived = wait_until(lambda: len(drained.of(SetParams)) == n and drained.of(SetParams))
        for thread in threads:
            thread.join(timeout=2 * DEFAULT_TIMEOUT_S)
        filler.close()
    assert sorted(accepted) == [100.0 + i for i in range(n)]
    # before: the pool's threads raced for room as the queue drained (e.g. 104, 100, 103, ...)
    assert [c.params["kp_nm_rad"] for c in arrived] == accepted
    assert [r.status_code for r in responses] == [202] * n
