"""The device end of a byte stream: a pseudo-terminal master, or a TCP listener
on 127.0.0.1 (or a Unix-domain stream socket) that serves one client at a time.

A driver opens :attr:`ServerLink.address` exactly as it opens real hardware: a
tty path (the pty's slave), or ``socket://127.0.0.1:<port>`` (pyserial's URL
for a serial-over-network bridge; :class:`hal.transports.slcan.SlcanBus` takes
it too). Why TCP exists here: Linux hands pty data to the reader through a
kernel workqueue that runs at normal priority, so on a loaded machine a pty
delivery can wait tens of milliseconds even between real-time threads
(measured: pty round trip p99 2.6-4.8 ms, max 9-25 ms; TCP loopback p99
0.55 ms, max 3.8 ms, same run, load 8 on 2 cores).

A Unix-domain stream socket (``unix://<path>``, in a private directory) carries the same
bytes without the TCP stack: a write of a tick's SLCAN frames costs ~9 us against ~18 us
over TCP loopback (docs/decisions/performance.md, "Emulated HAL, compiled decode"), and it
is delivered in the writer's system call as TCP's is (no workqueue as with a pty).
:class:`hal.transports.slcan.SlcanBus` opens it; pyserial (the IMU) does not.
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import tempfile
from pathlib import Path
from typing import Literal

from hal.transports import TransportError
from hal.transports.serial_port import PtyPair, open_pty_pair

LinkKind = Literal["pty", "tcp", "unix"]
SOCKET_PREFIX = "socket://"
UNIX_PREFIX = "unix://"


#: Send buffer asked for on both ends of a Unix link (the kernel caps it at
#: net.core.wmem_max). A Unix stream socket counts each write's whole buffer (~0.75 kB for a
#: 60 B tick) against the default 208 kB: 278 writes, a quarter of a second of the loop's
#: frames (or ~55 ms of the emulator's, one write per frame) before the writer is refused or
#: blocks, where TCP loopback holds 65 000. 4 MB brings that to seconds, as TCP has.
UNIX_SNDBUF = 1 << 22


def unix_stream_socket() -> socket.socket:
    """An AF_UNIX stream socket with :data:`UNIX_SNDBUF` asked for."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, UNIX_SNDBUF)
    return sock


def parse_unix_url(url: str) -> str:
    """``unix://<absolute path>`` -> the path; raises :class:`TransportError`."""
    path = url[len(UNIX_PREFIX):] if url.startswith(UNIX_PREFIX) else ""
    if not path.startswith("/"):
        raise TransportError(f"{url!r}: expected unix://<absolute path>")
    return path


def parse_socket_url(url: str) -> tuple[str, int]:
    """``socket://host:port`` -> (host, port); raises :class:`TransportError`."""
    if not url.startswith(SOCKET_PREFIX):
        raise TransportError(f"{url!r} is not a socket:// URL")
    host, _, port = url[len(SOCKET_PREFIX):].rpartition(":")
    if not host or not port.isdigit():
        raise TransportError(f"{url!r}: expected socket://host:port")
    return host, int(port)


class ServerLink:
    """Blocking-free byte I/O for an emulator thread: :meth:`wait` blocks in
    ``select`` (accepting a TCP client when one connects), :meth:`read` returns
    what is there, :meth:`write` never waits for the reader."""

    def __init__(self, kind: LinkKind = "pty", host: str = "127.0.0.1") -> None:
        self.kind = kind
        self.pty: PtyPair | None = None
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._unix_dir: str | None = None
        if kind == "pty":
            self.pty = open_pty_pair()
        elif kind == "tcp":
            self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((host, 0))
            self._listener.listen(1)
        elif kind == "unix":
            # a directory only this user can enter (mode 0700): no one else can connect
            self._unix_dir = tempfile.mkdtemp(prefix="prosthesis-link-")
            self._listener = unix_stream_socket()
            self._listener.bind(str(Path(self._unix_dir) / "link.sock"))
            self._listener.listen(1)
        else:
            raise TransportError(f"stream link: unknown kind {kind!r} (pty, tcp or unix)")
        self.clients = 0

    @property
    def address(self) -> str:
        if self.pty is not None:
            return self.pty.slave_path
        assert self._listener is not None
        if self.kind == "unix":
            return f"{UNIX_PREFIX}{self._listener.getsockname()}"
        host, port = self._listener.getsockname()[:2]
        return f"{SOCKET_PREFIX}{host}:{port}"

    def _fd(self) -> int | None:
        if self.pty is not None:
            return self.pty.master_fd
        if self._client is not None:
            return self._client.fileno()
        return self._listener.fileno() if self._listener is not None else None

    def wait(self, timeout_s: float) -> bool:
        """True when :meth:`read` has bytes (or the client hung up)."""
        fd = self._fd()
        if fd is None:
            return False
        readable, _, _ = select.select([fd], [], [], timeout_s)
        if not readable:
            return False
        if self._client is None and self._listener is not None:
            client, _ = self._listener.accept()
            if self.kind == "tcp":
                client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # frames go out now
            else:
                with contextlib.suppress(OSError):
                    client.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, UNIX_SNDBUF)
            self._client = client
            self.clients += 1
            return False
        return True

    def read(self) -> bytes:
        """The bytes available now; b"" when a TCP client left (the link listens again)."""
        fd = self._fd()
        if fd is None:
            return b""
        try:
            data = os.read(fd, 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        if not data and self._client is not None:
            self._drop_client()
        return data

    def write(self, data: bytes) -> None:
        """Write all of ``data`` (nothing to do while no TCP client is connected)."""
        fd = self.pty.master_fd if self.pty is not None else (
            self._client.fileno() if self._client is not None else None)
        if fd is None:
            return
        view = memoryview(data)
        try:
            while view:  # a frame or packet is never split between writers
                view = view[os.write(fd, view):]
        except OSError:
            if self._client is not None:
                self._drop_client()

    def _drop_client(self) -> None:
        if self._client is not None:
            with contextlib.suppress(OSError):
                self._client.close()
        self._client = None

    def close(self) -> None:
        if self.pty is not None:
            self.pty.close()
        self._drop_client()
        if self._listener is not None:
            with contextlib.suppress(OSError):
                self._listener.close()
            self._listener = None
        if self._unix_dir is not None:
            with contextlib.suppress(OSError):
                (Path(self._unix_dir) / "link.sock").unlink(missing_ok=True)
                os.rmdir(self._unix_dir)
            self._unix_dir = None
