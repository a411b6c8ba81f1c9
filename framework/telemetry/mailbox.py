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
import logging
import os
import select
import socket
import stat
import struct
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

from framework.telemetry.commands import (
    MAX_DATAGRAM,
    WHO_MAX,
    Command,
    CommandError,
    Estop,
    Reset,
    build_command,
    decode_command,
    encode_command,
)


class MailboxError(Exception):
    pass


def runtime_dir() -> Path:
    """The private directory of the loop's sockets and ring index: created 0700,
    and refused unless this user owns it and nobody else may enter it (another user
    who pre-created it could otherwise receive the e-stops)."""
    base = os.environ.get("PROSTHESIS_RUNTIME_DIR") or os.environ.get("XDG_RUNTIME_DIR")
    path = Path(base) if base else Path(tempfile.gettempdir()) / f"prosthesis-{os.getuid()}"
    path.mkdir(parents=True, exist_ok=True, mode=0o700)
    st = path.lstat()
    if not stat.S_ISDIR(st.st_mode):
        raise MailboxError(f"runtime directory {path} is not a directory (a link?): refusing it")
    if st.st_uid != os.getuid():
        raise MailboxError(f"runtime directory {path} is owned by uid {st.st_uid}, not {os.getuid()}: "
                           f"refusing it (set PROSTHESIS_RUNTIME_DIR to a directory of your own)")
    if st.st_mode & 0o077:
        raise MailboxError(f"runtime directory {path} has mode {stat.S_IMODE(st.st_mode):o}: "
                           f"others may enter it; refusing it (chmod 700 {path})")
    return path


def mailbox_path(name: str) -> Path:
    return runtime_dir() / f"{name}.mbox"


def estop_path(name: str) -> Path:
    """The e-stop's own socket: no other command is accepted there, and the loop reads
    it first every tick, so a full command queue can never hold an e-stop back."""
    return runtime_dir() / f"{name}.estop"


_LOG = logging.getLogger(__name__)
_UCRED = struct.Struct("3i")  # pid, uid, gid (SCM_CREDENTIALS)
#: SO_TIMESTAMPNS / SCM_TIMESTAMPNS (Linux, asm-generic and x86: 35; the socket module has no
#: name for it): the kernel stamps each datagram's arrival, the one order both sockets share
_SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("qq")
_ANCILLARY = socket.CMSG_SPACE(_UCRED.size) + socket.CMSG_SPACE(_TIMESPEC.size)
RESET_BEFORE_ESTOP = ("reset refused: it was sent {ago_ms:.3f} ms before the latest e-stop; only a reset "
                      "sent after an e-stop clears it")
#: At most this many datagrams per socket and tick: the whole kernel queue (10 by
#: default) many times over, yet bounded so a flood cannot stretch a tick.
DRAIN_MAX = 64


def parse_command(raw: bytes) -> Command:
    """The typed command in ``raw``; :class:`MailboxError` names what is wrong."""
    try:
        return decode_command(raw)
    except CommandError as exc:
        raise MailboxError(str(exc)) from None


def _bind_private(path: Path) -> socket.socket:
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    old = os.umask(0o177)  # the socket file is 0600 from the moment it exists
    try:
        sock.bind(str(path))
    finally:
        os.umask(old)
    os.chmod(path, 0o600)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError as exc:
        # without kernel stamps the order within one poll is unknown: MailboxServer.poll then
        # refuses every reset read in the same poll as an e-stop (the safe side)
        _LOG.warning("mailbox %s: no kernel arrival stamps (%s); a reset read with an e-stop is refused",
                     path.name, exc)
    sock.setblocking(False)
    return sock


class MailboxServer:
    """The loop's end: the command socket and the e-stop socket. ``poll`` never blocks.

    Both sockets are 0600 in the private runtime directory, and each datagram's
    sender credentials (SCM_CREDENTIALS) are checked: only this user (or root) is
    heard.
    """

    def __init__(self, name: str) -> None:
        self.path = mailbox_path(name)
        self.estop_path = estop_path(name)
        self._sock = _bind_private(self.path)
        self._estop = _bind_private(self.estop_path)
        self.rejected: list[tuple[bytes, str]] = []
        self._allowed = {0, os.getuid()}
        #: arrival (kernel, ns) of the newest e-stop read; a reset that arrived before it was
        #: sent before it, and must not clear it: the command queue is read after the e-stop
        #: socket and may lag it by ticks under a flood, so the read order is not the send order
        self.last_estop_ns = -1
        self._refused: dict[int, str] = {}  # id() of a command poll returned -> why it is refused
        # One poll(2) with a zero timeout tells whether either socket holds a datagram: the
        # common tick (nothing sent) costs one syscall instead of two recvmsg calls that
        # each raise BlockingIOError (about 4 us a tick together).
        self._poller = select.poll()
        self._poller.register(self._estop.fileno(), select.POLLIN)
        self._poller.register(self._sock.fileno(), select.POLLIN)

    def _drain(self, sock: socket.socket, limit: int, only_estop: bool, unstamped_ns: int = -1) -> list[Command]:
        commands: list[Command] = []
        for _ in range(limit):
            try:
                raw, ancillary, _flags, _addr = sock.recvmsg(MAX_DATAGRAM + 1, _ANCILLARY)
            except (BlockingIOError, InterruptedError):
                break
            uid = None
            arrival = -1
            for level, kind, data in ancillary:
                if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS and len(data) >= _UCRED.size:
                    uid = _UCRED.unpack(data[:_UCRED.size])[1]
                elif level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack(data[:_TIMESPEC.size])
                    arrival = sec * 1_000_000_000 + nsec
            if uid not in self._allowed:
                self.rejected.append((raw[:64], f"sender uid {uid} is not this user: ignored"))
                continue
            try:
                command = parse_command(raw)
            except MailboxError as exc:
                self.rejected.append((raw[:64], str(exc)))
                continue
            if only_estop and not isinstance(command, Estop):
                self.rejected.append((raw[:64], "only estop is accepted on the e-stop socket"))
                continue
            if arrival < 0:
                # no kernel stamp: an e-stop counts from when it was read, a command from before
                # this poll read the e-stop socket, so a reset of the same poll is refused
                arrival = time.time_ns() if only_estop or unstamped_ns < 0 else unstamped_ns
            if only_estop:
                self.last_estop_ns = max(self.last_estop_ns, arrival)
            elif isinstance(command, Reset) and arrival < self.last_estop_ns:
                ago = (self.last_estop_ns - arrival) / 1e6
                self._refused[id(command)] = RESET_BEFORE_ESTOP.format(ago_ms=ago)
            commands.append(command)
        return commands

    def refusal(self, command: Command) -> str | None:
        """Why the mailbox refuses ``command`` of the last :meth:`poll` (a reset sent before
        an e-stop), or None: the loop answers it as rejected instead of handling it."""
        return self._refused.get(id(command)) if self._refused else None

    def poll(self, max_commands: int = DRAIN_MAX) -> list[Command]:
        """E-stops first (their own socket), then the command queue, both drained."""
        if self._refused:
            self._refused.clear()
        ready = self._poller.poll(0)
        if not ready:
            return []
        # drain both whenever either is readable: the e-stop socket stays first either way
        before_estops = time.time_ns()
        return (self._drain(self._estop, DRAIN_MAX, True)
                + self._drain(self._sock, max_commands, False, before_estops))

    def close(self) -> None:
        for sock, path in ((self._sock, self.path), (self._estop, self.estop_path)):
            with contextlib.suppress(KeyError, ValueError):
                self._poller.unregister(sock)
            sock.close()
            with contextlib.suppress(FileNotFoundError):
                path.unlink()


class MailboxClient:
    """A sender in any process (dashboard, CLI, tests)."""

    #: how long a send retries a full queue before it reports it (a tick is 1-6 ms)
    RETRY_S = 0.05

    def __init__(self, name: str, retry_s: float | None = None) -> None:
        self.path = mailbox_path(name)
        self.estop_path = estop_path(name)
        self.retry_s = self.RETRY_S if retry_s is None else retry_s
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.setblocking(False)

    def send(self, cmd: str, who: str = "unknown", **args: Any) -> str:
        """Send a command; returns its id. Raises MailboxError if the command is
        invalid (as the loop would judge it) or the loop is not there, or the queue
        stayed full for ``retry_s``. An e-stop goes to its own socket."""
        cid = args.pop("id", None) or uuid.uuid4().hex[:12]
        try:
            command = build_command(cmd, who=who[:WHO_MAX], id=cid, **args)
        except CommandError as exc:
            raise MailboxError(str(exc)) from None
        raw = encode_command(command)
        target = self.estop_path if isinstance(command, Estop) else self.path
        deadline = time.monotonic() + self.retry_s
        while True:
            try:
                self._sock.sendto(raw, str(target))
                return cid
            except (FileNotFoundError, ConnectionRefusedError) as exc:
                raise MailboxError(f"no control loop listening at {target}") from exc
            except PermissionError as exc:
                raise MailboxError(f"not allowed to reach the control loop at {target}: {exc}") from exc
            except BlockingIOError as exc:
                if time.monotonic() >= deadline:
                    raise MailboxError(f"control loop mailbox stayed full for {self.retry_s * 1e3:.0f} ms") from exc
                time.sleep(0.0005)  # the loop drains every tick; wait for a slot

    def close(self) -> None:
        self._sock.close()
