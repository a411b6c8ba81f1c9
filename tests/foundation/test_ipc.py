"""Local IPC owned by its user, and an e-stop that no other traffic can block."""

from __future__ import annotations

import json
import os
import socket
import stat
import threading
from pathlib import Path

import pytest

from framework.telemetry import TelemetryReader, TelemetryWriter, index_path
from framework.telemetry.commands import Estop, Mark
from framework.telemetry.mailbox import MailboxClient, MailboxError, MailboxServer, runtime_dir
from framework.telemetry.ring import RingError

NOBODY = 65534


def test_runtime_dir_must_be_private_and_ours(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    shared = tmp_path / "shared"
    shared.mkdir(mode=0o755)
    shared.chmod(0o755)
    monkeypatch.setenv("PROSTHESIS_RUNTIME_DIR", str(shared))
    with pytest.raises(MailboxError, match="mode 755"):
        runtime_dir()
    shared.chmod(0o700)
    if os.getuid() == 0:  # as root we can make it another user's, as an attacker would
        os.chown(shared, NOBODY, NOBODY)
        with pytest.raises(MailboxError, match=f"owned by uid {NOBODY}"):
            MailboxServer("x")
        os.chown(shared, 0, 0)
    assert runtime_dir() == shared


def test_sockets_are_0600_and_strangers_are_not_heard(telemetry_name: str) -> None:
    server = MailboxServer(telemetry_name)
    try:
        for path in (server.path, server.estop_path):
            assert stat.S_IMODE(path.stat().st_mode) == 0o600
        if os.getuid() != 0:
            return
        # open every door an attacker might find open, so only the credential check stands
        private = runtime_dir()
        private.chmod(0o755)
        server.estop_path.chmod(0o666)
        pid = os.fork()
        if pid == 0:  # pragma: no cover - child
            try:
                os.setuid(NOBODY)
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                sock.sendto(b'{"cmd":"estop","who":"stranger"}', str(server.estop_path))
            finally:
                os._exit(0)
        os.waitpid(pid, 0)
        private.chmod(0o700)
        assert server.poll() == []
        assert any(f"sender uid {NOBODY}" in why for _raw, why in server.rejected)
    finally:
        server.close()


def test_estop_gets_through_a_flooded_command_queue(telemetry_name: str) -> None:
    server = MailboxServer(telemetry_name)
    flooder = MailboxClient(telemetry_name, retry_s=0.0)
    stop = threading.Event()
    full = threading.Event()

    def flood() -> None:
        while not stop.is_set():
            try:
                flooder.send("mark", who="flood", note="x")
            except MailboxError:
                full.set()  # the queue is full: exactly the state to test
                stop.wait(0.0005)

    thread = threading.Thread(target=flood, daemon=True)
    thread.start()
    try:
        assert full.wait(30.0)
        estop_id = MailboxClient(telemetry_name).send("estop", who="clinician", reason="flooded")
        commands = server.poll()
        assert isinstance(commands[0], Estop) and commands[0].id == estop_id  # first, this very poll
        assert all(isinstance(c, Mark) for c in commands[1:])
        assert len(commands) > 8  # the queue is drained, not 8 per tick
    finally:
        stop.set()
        thread.join(5.0)
        server.close()


def test_only_estop_is_accepted_on_the_estop_socket(telemetry_name: str) -> None:
    server = MailboxServer(telemetry_name)
    try:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.sendto(b'{"cmd":"reset","who":"x"}', str(server.estop_path))
        assert server.poll() == []
        assert any("only estop" in why for _raw, why in server.rejected)
    finally:
        server.close()


def test_ring_segments_are_private_random_and_single_producer(telemetry_name: str) -> None:
    writer = TelemetryWriter(telemetry_name, 64, {"a": 1})
    try:
        index = index_path(telemetry_name)
        assert stat.S_IMODE(index.stat().st_mode) == 0o600
        names = index.read_text()
        assert f"pc{os.getuid()}_" in names
        seg = next(p for p in Path("/dev/shm").iterdir() if telemetry_name in p.name and p.name.endswith(".ticks"))
        assert seg.stat().st_uid == os.getuid()
        data = json.loads(names)
        index.write_text(json.dumps({**data, "pid": os.getppid()}))  # as if another live loop held it
        with pytest.raises(RingError, match=f"in use by the loop of pid {os.getppid()}"):
            TelemetryWriter(telemetry_name, 64, {})
        index.write_text(names)
        reader = TelemetryReader(telemetry_name)
        assert reader.metadata == {"a": 1}
        reader.close()
        if os.getuid() == 0:
            os.chown(index, NOBODY, NOBODY)
            with pytest.raises(RingError, match=f"owned by uid {NOBODY}"):
                TelemetryReader(telemetry_name)
            os.chown(index, 0, 0)
    finally:
        writer.close()
    assert not index.exists()
    with pytest.raises(RingError, match="no telemetry ring"):
        TelemetryReader(telemetry_name)
