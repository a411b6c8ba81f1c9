"""UDP sockets on 127.0.0.1 (or a configured host on the prosthesis network)."""

from __future__ import annotations

import socket

from hal.transports import TransportError

MAX_DATAGRAM = 65507


def open_udp_receiver(host: str, port: int, timeout_s: float = 0.05,
                      rcvbuf: int = 1 << 18) -> socket.socket:
    """A bound datagram socket whose ``recv`` times out (so receivers can stop)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise TransportError(f"udp: cannot bind {host}:{port}: {exc}") from exc
    sock.settimeout(timeout_s)
    return sock


def open_udp_sender() -> socket.socket:
    return socket.socket(socket.AF_INET, socket.SOCK_DGRAM)


def bound_port(sock: socket.socket) -> int:
    port: int = sock.getsockname()[1]
    return port
