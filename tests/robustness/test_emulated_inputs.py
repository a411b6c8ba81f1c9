"""End to end: generated bad input into a running loop in emulated mode.

One loop (configs/emulated_rubber_floor.yaml through hal.open: the real drivers and
transports against the emulator process) runs in a thread for the whole module. Each
hypothesis example sends a batch of bad insole datagrams (UDP 127.0.0.1, to the insole
driver's port) and bad command datagrams (to the loop's mailbox socket), then waits until
the loop has done more ticks; the invariants are checked on every tick the loop wrote:
torques finite and within the device's limits, tick sequence without gaps, the loop
alive. The last test sends an e-stop and checks it is honoured within one tick, then
stops the loop and checks the summary counts every tick. Ticks are counted, never timed.

An observer wraps ``hal.write`` to note what the real loop wrote; it changes nothing.
"""

from __future__ import annotations

import gc
import itertools
import math
import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from framework.config.loader import load_config
from framework.loop import ControlLoop
from framework.signals import JointCommand
from framework.telemetry.mailbox import MailboxClient, MailboxServer
from hal.codecs import insole_udp as insl
from tests.conftest import CONFIGS
from tests.waiting import wait_until

# the generated datagrams are large; their repr in a failure report is not worth a warning
pytestmark = pytest.mark.filterwarnings("ignore::hypothesis.errors.HypothesisWarning")
BOUNDED = settings(max_examples=15, deadline=None, derandomize=True, database=None,
                   suppress_health_check=[HealthCheck.too_slow])


@dataclass(frozen=True)
class Written:
    seq: int
    torques: dict[str, float]
    enabled: bool
    estopped: bool


@dataclass
class Running:
    loop: ControlLoop
    written: list[Written]
    thread: threading.Thread
    summary: dict[str, Any]
    limits: dict[str, float]
    name: str

    @property
    def mailbox(self) -> MailboxServer:
        assert self.loop.mailbox is not None
        return self.loop.mailbox


@pytest.fixture(scope="module")
def running() -> Iterator[Running]:
    name = f"robust_{os.getpid()}_{uuid.uuid4().hex[:6]}"
    config = load_config(CONFIGS / "emulated_rubber_floor.yaml", [
        f"telemetry.name={name}", "safety.estop_mode=zero_torque", "sim.end_on_fall=false"])
    loop = ControlLoop.from_config(config)
    written: list[Written] = []
    write = loop.hal.write

    def observed(cmd: JointCommand) -> None:
        written.append(Written(loop.seq, dict(cmd.torque_nm), cmd.enabled, loop.safety.estopped))
        write(cmd)

    loop.hal.write = observed  # type: ignore[method-assign, assignment]
    summary: dict[str, Any] = {}
    thread = threading.Thread(target=lambda: summary.update(loop.run()), name="robust-loop", daemon=True)
    thread.start()
    limits = {j: getattr(config.device.joints, j).torque_limit_nm for j in loop.joint_names}
    try:
        wait_until(lambda: len(written) > 20 or not thread.is_alive(), what="the loop running")
        yield Running(loop, written, thread, summary, limits, name)
    finally:
        if thread.is_alive():
            loop.request_stop("test over")
            thread.join(60)
        loop.close()
        gc.unfreeze()


def _check(run: Running, start: int) -> None:
    """The invariants on every tick written since ``start``."""
    ticks = run.written[start:]
    for prev, cur in itertools.pairwise(ticks):
        assert cur.seq == prev.seq + 1, f"tick {prev.seq} followed by {cur.seq}"
    for tick in ticks:
        for joint, tau in tick.torques.items():
            assert math.isfinite(tau), f"tick {tick.seq}: {joint} torque {tau}"
            assert abs(tau) <= run.limits[joint] + 1e-9, f"tick {tick.seq}: {joint} {tau} N m"


def _advance(run: Running, ticks: int) -> int:
    n = len(run.written)
    wait_until(lambda: len(run.written) >= n + ticks or not run.thread.is_alive(),
               what=f"{ticks} more ticks")
    assert run.thread.is_alive(), f"the loop stopped: {run.summary.get('stop_reason')}"
    return n


json_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                         st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=40))
json_values = st.recursive(json_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=10), inner, max_size=4)), max_leaves=12)
command_datagrams = st.one_of(
    st.binary(max_size=1500),
    st.integers(1, 5000).map(lambda n: b"[" * n),  # deep nesting (RecursionError on main)
    st.integers(1, 6000).map(lambda n: b'{"cmd":"mark","x":' + b"1" * n + b"}"),  # int digit limit
    st.builds(lambda cmd, fields: __import__("json").dumps({"cmd": cmd, **fields}).encode(),
              st.sampled_from(["mark", "swap", "set_params", "trial_meta", "trial_start", "trial_stop",
                               "Estop", "", "bogus"]),
              st.dictionaries(st.sampled_from(["who", "id", "slot", "type", "params", "note", "fields",
                                               "reason", "x"]), json_values, max_size=5)))
#: (cells, sequence ahead of the genuine stream, t_send shift ns, Fz): a burst of 8 frames
#: built at send time, numbered next in line, so only the driver's time and content checks
#: stand between them and the estimator (on main such a burst stayed the newest frame for
#: ~40 ms, the genuine ones dropped as late).
insole_forgeries = st.tuples(st.sampled_from([0, 3, 100, 102, 101]), st.integers(1, 3),
                             st.sampled_from([0, 3600 * 10**9, -3600 * 10**9]),
                             st.sampled_from([math.nan, math.inf, 1e9, 50.0]))
insole_datagrams = st.one_of(st.binary(max_size=400), insole_forgeries)


def _insole_bytes(item: bytes | tuple[int, int, int, float], last_seq: int) -> list[bytes]:
    if isinstance(item, bytes):
        return [item]
    n, ahead, shift_ns, fz = item
    now = time.time_ns()
    return [insl.encode(insl.InsolePacket(last_seq + ahead + i, now, now + shift_ns, insl.FLAG_CLOCK_SYNCED,
                                          np.full(n, 50.0), fz, 0.0, 0.0, 0.0)) for i in range(8)]


@BOUNDED
@given(commands=st.lists(command_datagrams, max_size=6), datagrams=st.lists(insole_datagrams, max_size=8))
def test_bad_commands_and_insole_datagrams_into_the_running_loop(
        running: Running, commands: list[bytes],
        datagrams: list[bytes | tuple[int, int, int, float]]) -> None:
    run = running
    insole = run.loop.hal.insole
    port = getattr(insole, "port", None)
    assert port
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
        for datagram in datagrams:
            last = getattr(insole, "_last_seq", None) or 0
            for raw in _insole_bytes(datagram, last):
                udp.sendto(raw, ("127.0.0.1", port))
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as unix:
        unix.settimeout(10.0)
        for raw in commands:
            unix.sendto(raw, str(run.mailbox.path))
    start = _advance(run, 3)
    _check(run, max(start - 3, 0))


def test_the_three_cell_datagram_of_issue_11_never_reaches_the_estimator(running: Running) -> None:
    """On main: one CRC-valid 3-cell frame raised in the estimator and stopped the loop."""
    run = running
    insole = run.loop.hal.insole
    rejected = getattr(insole, "rejected", None)
    assert rejected is not None
    # The module's loop is shared: the previous test's datagrams may still be queued behind the
    # insole's per-tick bound, and their refusals would land in this count. Drain first: three
    # ticks in which no poll stopped at the bound.
    def drained() -> bool:
        deferred = insole.deferred_polls
        _advance(run, 3)
        return bool(insole.deferred_polls == deferred)

    wait_until(drained, what="the insole's receive queue drained")
    before = rejected["content"]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
        for _burst in range(5):
            for raw in _insole_bytes((3, 1, 0, 50.0), getattr(insole, "_last_seq", None) or 0):
                udp.sendto(raw, ("127.0.0.1", getattr(insole, "port", 0)))
            start = _advance(run, 4)
            _check(run, start)
    wait_until(lambda: rejected["content"] - before >= 40, what="40 refused frames")
    assert rejected["content"] - before == 40
    stages = [e for e in run.loop.events if e["kind"] == "stage_failed"]
    assert stages == [], stages


def test_estop_after_the_bad_input_is_honoured_within_one_tick(running: Running) -> None:
    run = running
    _advance(run, 3)
    assert not run.loop.safety.estopped
    client = MailboxClient(run.name)
    # the module's loop bound its sockets before the per-test runtime directory was set
    client.path, client.estop_path = run.mailbox.path, run.mailbox.estop_path
    try:
        n0 = len(run.written)  # the tick now in flight may have read its commands already
        client.send("estop", who="robustness", reason="end of the bad input")
    finally:
        client.close()
    _advance(run, 3)
    first = next(i for i, w in enumerate(run.written) if w.estopped)
    assert first <= n0 + 1, f"e-stop sent at tick {n0}, honoured at {first}"
    assert all(tau == 0.0 for tau in run.written[first].torques.values())
    run.loop.request_stop("test over")
    run.thread.join(60)
    assert not run.thread.is_alive()
    _check(run, 0)
    # the record is complete: every tick written, numbered 0..n-1, counted in the summary
    assert [w.seq for w in run.written] == list(range(len(run.written)))
    assert run.summary["ticks"] == len(run.written)
    assert run.summary["stop_reason"] in ("test over", "stop requested: test over") or \
        "test over" in run.summary["stop_reason"]
    rejected = [e for e in run.summary["safety_events"] if e["kind"] == "command_rejected"]
    stages = [e for e in run.summary["safety_events"] if e["kind"] == "stage_failed"]
    assert stages == [], stages  # no bad input made a stage fail: the edges refused it
    assert rejected, "the malformed commands were answered"
    insole_health = run.loop.hal.insole.health(0.0) if run.loop.hal.insole is not None else None
    assert insole_health is not None and insole_health.errors > 0
