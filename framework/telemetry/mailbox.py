"""Non-blocking command mailbox: other processes -> the control loop.

A Unix datagram socket bound by the loop. Each command is one datagram of
JSON, so messages are atomic and many senders need no lock. The loop drains
at most a few datagrams per tick with non-blocking ``recv``; a sender never
waits for the loop (a full socket buffer is reported to the sender).

Commands are the typed union of :mod:`framework.telemetry.commands`,
validated here before the loop sees them. Every command carries ``who`` and an
``id``; the loop answers through the event ring (``command_applied`` /
``command_rejected`` with the id in the event's ``ref`` field).
"""

from __future__ import annotations

import contextlib
import os
import socket
import tempfile
import uuid
from pathlib import Path
from typing import Any

from framework.telemetry.commands import (
    MAX_DATAGRAM,
    WHO_MAX,
    Command,
    CommandError,
    build_command,
    decode_command,
    encode_command,
)


class MailboxError(Exception):
    pass


def runtime_dir() -> Path:
    base = os.environ.get("PROSTHESIS_RUNTIME_DIR") or os.environ.get("XDG_RUNTIME_DIR")
    path = Path(base) if base else Path(tempfile.gettempdir()) / f"prosthesis-{os.getuid()}"
    path.mkdir(parents=True, exist_ok=True, mode=0o700)
    return path


def mailbox_path(name: str) -> Path:
    return runtime_dir() / f"{name}.mbox"


def parse_command(raw: bytes) -> Command:
    """The typed command in ``raw``; :class:`MailboxError` names what is wrong."""
    try:
        return decode_command(raw)
    except CommandError as exc:
        raise MailboxError(str(exc)) from None


class MailboxServer:
    """The loop's end. ``poll`` never blocks."""

    def __init__(self, name: str) -> None:
        self.path = mailbox_path(name)
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(str(self.path))
        self._sock.setblocking(False)
        self.rejected: list[tuple[bytes, str]] = []

    def poll(self, max_commands: int = 8) -> list[Command]:
        commands: list[Command] = []
        for _ in range(max_commands):
            try:
                raw = self._sock.recv(MAX_DATAGRAM + 1)
            except (BlockingIOError, InterruptedError):
                break
            try:
                commands.append(parse_command(raw))
            except MailboxError as exc:
                self.rejected.append((raw[:64], str(exc)))
        return commands

    def close(self) -> None:
        self._sock.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()


class MailboxClient:
    """A sender in any process (dashboard, CLI, tests)."""

    def __init__(self, name: str) -> None:
        self.path = mailbox_path(name)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.setblocking(False)

    def send(self, cmd: str, who: str = "unknown", **args: Any) -> str:
        """Send a command; returns its id. Raises MailboxError if the command is
        invalid (as the loop would judge it) or the loop is not there."""
        cid = args.pop("id", None) or uuid.uuid4().hex[:12]
        try:
            command = build_command(cmd, who=who[:WHO_MAX], id=cid, **args)
        except CommandError as exc:
            raise MailboxError(str(exc)) from None
        raw = encode_command(command)
        try:
            self._sock.sendto(raw, str(self.path))
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            raise MailboxError(f"no control loop listening at {self.path}") from exc
        except BlockingIOError as exc:
            raise MailboxError("control loop mailbox is full") from exc
        return cid

    def close(self) -> None:
        self._sock.close()
