"""Serial ports through pyserial; pseudo-terminal pairs stand in for USB serial."""

from __future__ import annotations

import contextlib
import os
import tty
from dataclasses import dataclass

import serial

from hal.transports import TransportError


def open_serial(port: str, baudrate: int, timeout_s: float = 0.02) -> serial.Serial:
    """Open ``port`` (a device path or a pyserial URL) raw, 8N1, with a read timeout."""
    try:
        return serial.serial_for_url(port, baudrate=baudrate, timeout=timeout_s,
                                     write_timeout=0.1, exclusive=False)
    except (serial.SerialException, ValueError, OSError) as exc:
        raise TransportError(f"serial: cannot open {port!r} at {baudrate} baud: {exc}") from exc


@dataclass
class PtyPair:
    """A pseudo-terminal: the emulator owns ``master_fd``, the driver opens ``slave_path``.

    The slave stays open here too, so the master does not see EIO while the
    driver reopens the port.
    """

    master_fd: int
    slave_fd: int
    slave_path: str

    def close(self) -> None:
        for fd in (self.master_fd, self.slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)


def open_pty_pair() -> PtyPair:
    master, slave = os.openpty()
    # Raw mode: no echo, no CR/LF translation, no signal characters in binary data.
    tty.setraw(master)
    tty.setraw(slave)
    return PtyPair(master, slave, os.ttyname(slave))
