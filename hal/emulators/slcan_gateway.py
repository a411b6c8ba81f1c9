"""An SLCAN adapter emulator: a pseudo-terminal speaking the SLCAN ASCII
protocol on one side and a python-can bus (``virtual``, in the emulator
process) on the other.

The driver process opens the pty's slave with python-can's ``slcan``
interface, exactly as it would open a USB-CAN adapter; the emulators sit on
the gateway's virtual channel. Standard data frames (``tIIIL<data>``) are
forwarded both ways; adapter commands (``S8``, ``O``, ``C``...) are accepted
and ignored.
"""

from __future__ import annotations

import logging
import os
import select
import threading

import can

from hal.transports.can_bus import CanBusConfig, SharedCanBus, open_bus
from hal.transports.serial_port import PtyPair, open_pty_pair

log = logging.getLogger(__name__)


def encode_slcan(can_id: int, data: bytes) -> bytes:
    return b"t%03X%d%s\r" % (can_id, len(data), data.hex().upper().encode())


def decode_slcan(line: bytes) -> tuple[int, bytes] | None:
    """A ``t`` line (without the terminator) -> (id, data); None for anything else."""
    if len(line) < 5 or line[:1] != b"t":
        return None
    try:
        can_id, dlc = int(line[1:4], 16), int(line[4:5])
        data = bytes.fromhex(line[5:5 + 2 * dlc].decode())
    except ValueError:
        return None
    return (can_id, data) if len(data) == dlc <= 8 else None


class _Forward(can.Listener):
    def __init__(self, gateway: SlcanGateway) -> None:
        self.gateway = gateway

    def on_message_received(self, msg: can.Message) -> None:
        if not msg.is_error_frame and not msg.is_remote_frame and not msg.is_extended_id:
            self.gateway.write(encode_slcan(msg.arbitration_id, bytes(msg.data)))


class SlcanGateway:
    def __init__(self, can_config: CanBusConfig) -> None:
        self.can_config = can_config
        self.pty: PtyPair = open_pty_pair()
        self.bus: SharedCanBus | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._write_lock = threading.Lock()
        self.frames_in = 0
        self.frames_out = 0

    @property
    def port(self) -> str:
        return self.pty.slave_path

    def start(self) -> None:
        if self.bus is not None:
            return
        self.bus = SharedCanBus(self.can_config, open_bus(self.can_config))
        self.bus.add_listener(_Forward(self))
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="slcan-gateway", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None
        if self.bus is not None:
            self.bus.close()
            self.bus = None
        self.pty.close()

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        with self._write_lock:
            try:
                while view:
                    view = view[os.write(self.pty.master_fd, view):]
                self.frames_out += 1
            except OSError as exc:
                log.debug("slcan gateway write: %s", exc)

    def _run(self) -> None:
        buffer = b""
        while not self._stop.is_set():
            readable, _, _ = select.select([self.pty.master_fd], [], [], 0.05)
            if not readable:
                continue
            try:
                buffer += os.read(self.pty.master_fd, 4096)
            except OSError:
                self._stop.wait(0.01)
                continue
            *lines, buffer = buffer.split(b"\r")
            for line in lines:
                frame = decode_slcan(line)
                if frame is not None and self.bus is not None:
                    self.bus.send(*frame)
                    self.frames_in += 1
