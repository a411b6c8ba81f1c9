"""A command the loop does not answer is reported "unanswered" after the configured
`dashboard.command_answer_timeout_s`, measured on an injected wall clock."""

from __future__ import annotations

from pathlib import Path

import pytest

from dashboard.commands import CommandService
from framework.config import ConfigError
from framework.config.loader import load_config
from tests.dashboard.conftest import write_config
from tests.dashboard.synthetic import SyntheticLoop


def test_unanswered_after_the_configured_timeout(tmp_path: Path, telemetry_name: str) -> None:
    config = load_config(write_config(tmp_path / "trial.yaml", telemetry_name,
                                      command_answer_timeout_s=2.0))
    clock = [1_000_000_000_000]
    loop = SyntheticLoop(telemetry_name)  # not started: nobody reads the mailbox yet
    try:
        commands = CommandService(config, wall_ns=lambda: clock[0])
        late = commands.send("mark", who="olivia", note="late")
        clock[0] += 1_999_000_000
        commands.observe([])
        assert late.status == "sent"  # 1.999 s: still waiting
        clock[0] += 2_000_000
        commands.observe([])
        assert late.status == "unanswered" and late.done.is_set()  # 2.001 s
        loop.run_ticks(1)
        assert [c[0] for c in loop.commands_seen] == ["mark"]  # it was sent, only not answered
    finally:
        loop.stop()


def test_answer_timeout_is_validated(tmp_path: Path, telemetry_name: str) -> None:
    with pytest.raises(ConfigError, match="command_answer_timeout_s"):
        load_config(write_config(tmp_path / "trial.yaml", telemetry_name,
                                 command_answer_timeout_s=0.0))


def test_a_late_answer_replaces_unanswered(tmp_path: Path, telemetry_name: str) -> None:
    """A gain change is answered after its build (session 23), which may outlast the answer
    timeout: the answer that comes later is still taken (before: it stayed "unanswered")."""
    config = load_config(write_config(tmp_path / "trial.yaml", telemetry_name,
                                      command_answer_timeout_s=2.0))
    clock = [1_000_000_000_000]
    loop = SyntheticLoop(telemetry_name)
    try:
        commands = CommandService(config, wall_ns=lambda: clock[0])
        change = commands.send("set_params", who="olivia", slot="knee", params={"kp_nm_rad": 55.0}, type="joint_pd")
        clock[0] += 2_001_000_000
        commands.observe([])
        assert change.status == "unanswered"
        late = {"kind": "command_applied", "ref": change.id, "detail": f"{change.id} set_params", "tick_seq": 9}
        assert commands.observe([late]) == [change]
        assert (change.status, change.answered_tick) == ("applied", 9)
        knee = next(c for c in commands.candidates("knee") if c.type == "joint_pd")
        assert knee.params["kp_nm_rad"] == 55.0  # the dashboard now shows the applied gain
    finally:
        commands.close()
        loop.stop()


def test_an_answer_seen_before_the_send_returns_is_not_lost(tmp_path: Path, telemetry_name: str) -> None:
    """The loop may answer, and the frame pump observe the answer, between the datagram's
    send and the sending thread's next step (a loaded machine: session 23's browser run saw
    a swap "unanswered" so). Before: the command was tracked only after the send returned,
    so that answer matched nothing and the command read "unanswered" after the timeout."""
    config = load_config(write_config(tmp_path / "trial.yaml", telemetry_name))
    loop = SyntheticLoop(telemetry_name)
    commands = CommandService(config)
    try:
        real_send = commands._mailbox.send

        def send(cmd: str, who: str = "unknown", **args: object) -> str:  # the real send, observed
            cid = real_send(cmd, who=who, **args)
            loop.run_ticks(1)  # the loop reads it and answers
            assert [c[0] for c in loop.commands_seen] == ["mark"]
            commands.observe([{"kind": "command_applied", "ref": cid, "detail": f"{cid} mark", "tick_seq": 0}])
            return cid

        commands._mailbox.send = send  # type: ignore[method-assign]
        mark = commands.send("mark", who="olivia", note="quick")
        assert (mark.status, mark.answered_tick) == ("applied", 0) and mark.done.is_set()
    finally:
        commands.close()
        loop.stop()
