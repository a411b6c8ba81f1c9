"""E-stop and reset interleaved through the real mailbox (red team, session 22).

The e-stop has its own socket, read first every tick, so a flood on the command queue can
never hold it back. Found: the same ordering let a reset sent *before* an e-stop clear it:
both in one tick (the e-stop read first, then the reset from the queue), or, under a flood,
the reset read ticks after the e-stop it preceded. The e-stop was lost: the tick after it
wrote full torque again. Now the mailbox orders the two sockets by the kernel's arrival
stamp (SO_TIMESTAMPNS) and the loop answers such a reset ``command_rejected``.

Real parts: the loop's MailboxServer (Unix datagram sockets), clients in this process, the
loop stepped in lockstep on the stand-in HAL.
"""

from __future__ import annotations

import socket

import pytest

from framework.config import load_config
from framework.loop import ControlLoop
from framework.telemetry import MailboxClient, MailboxError
from tests.conftest import CONFIGS


def make_loop(name: str) -> ControlLoop:
    config = load_config(CONFIGS / "bench_stand.yaml", ["scheduler.realtime=false", f"telemetry.name={name}",
                                                        "safety.estop_mode=zero_torque"])
    loop = ControlLoop.from_config(config, telemetry=True)
    loop.hal.start()
    return loop


def answer(loop: ControlLoop, cid: str) -> dict[str, str]:
    (found,) = [e for e in loop.events if e.get("ref") == cid]
    return found


@pytest.mark.parametrize("kernel_stamps", [True, False], ids=["kernel-stamps", "no-kernel-stamps"])
def test_a_reset_sent_before_an_estop_in_the_same_tick_does_not_clear_it(telemetry_name: str,
                                                                         kernel_stamps: bool) -> None:
    loop = make_loop(telemetry_name)
    if not kernel_stamps:  # a kernel without SO_TIMESTAMPNS: the mailbox must stay on the safe side
        mailbox = loop.mailbox
        assert mailbox is not None
        for sock in (mailbox._sock, mailbox._estop):
            sock.setsockopt(socket.SOL_SOCKET, 35, 0)  # SO_TIMESTAMPNS off
    client = MailboxClient(telemetry_name)
    try:
        for i in range(20):
            loop.tick(i, i * loop.dt, 0.0)
        assert abs(float(loop.rec["torque_cmd_nm"][0])) > 0.1
        reset = client.send("reset", who="operator-a")  # queued first ...
        estop = client.send("estop", who="clinician-b", reason="subject stumbled")  # ... the e-stop after it
        loop.tick(20, 20 * loop.dt, 0.0)  # both read in this tick: the e-stop socket first
        assert loop.safety.estopped  # before: cleared by the earlier reset in the same tick
        assert float(loop.rec["torque_cmd_nm"][0]) == 0.0 and float(loop.rec["torque_cmd_nm"][1]) == 0.0
        assert answer(loop, estop)["kind"] == "command_applied"
        refused = answer(loop, reset)
        assert refused["kind"] == "command_rejected" and "ms before the latest e-stop" in refused["detail"]
        # a reset sent after the e-stop does clear it
        later = client.send("reset", who="operator-a")
        loop.tick(21, 21 * loop.dt, 0.0)
        assert answer(loop, later)["kind"] == "command_applied" and not loop.safety.estopped
    finally:
        client.close()
        loop.hal.stop()
        loop.close()


def test_behind_a_full_queue_of_marks_a_reset_before_an_estop_is_refused(telemetry_name: str) -> None:
    loop = make_loop(telemetry_name)
    flood = MailboxClient(telemetry_name, retry_s=0.0)
    operator = MailboxClient(telemetry_name)
    try:
        ids = []
        while True:  # a flood fills the kernel's queue
            try:
                ids.append(flood.send("mark", who="flood", note=f"m{len(ids)}"))
            except MailboxError:
                break
        loop.tick(0, 0.0, 0.0)  # drained (the queue holds fewer than a tick reads)
        for _ in range(len(ids) - 1):  # full again but for one place: the reset's
            ids.append(flood.send("mark", who="flood", note="x"))
        reset = operator.send("reset", who="operator-a")
        estop = operator.send("estop", who="clinician-b")
        assert loop.tick(1, loop.dt, 0.0)
        assert answer(loop, estop)["kind"] == "command_applied"
        assert answer(loop, reset)["kind"] == "command_rejected"
        assert {answer(loop, cid)["kind"] for cid in ids} == {"command_applied"}  # the flood is answered too
        assert loop.safety.estopped and float(loop.rec["torque_cmd_nm"][0]) == 0.0
    finally:
        flood.close()
        operator.close()
        loop.hal.stop()
        loop.close()
