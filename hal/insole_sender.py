"""The insole sender: the program that runs on the insole computer.

It reads scans from a pluggable source, computes the summary (Fz, My, CoP)
over the shared cell layout and sends INSL frames over UDP
(:mod:`hal.codecs.insole_udp`) at a fixed rate. Sources: ``simulated`` (a
deterministic synthetic gait, or the simulated world in emulated mode),
``replay`` (a recorded trial: ``.npz`` with ``t_s`` and ``cells_kpa``).

``prosthesis insole-sender`` calls :func:`insole_sender_main`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from framework.config.device import InsoleGeometry
from framework.insole import InsoleLayout, insole_layout
from framework.signals import FloatArray
from hal.codecs import insole_udp as codec
from hal.faults import FaultChannel, FaultKind, FaultyLink
from hal.transports.udp import open_udp_sender

log = logging.getLogger(__name__)


class InsoleSenderError(ValueError):
    """Bad sender arguments (source, rate, replay file)."""


@dataclass(frozen=True, slots=True)
class Scan:
    """One scan: its number, when it was taken (wall clock, ns) and the cells (kPa)."""

    number: int
    t_sample_ns: int
    cells_kpa: FloatArray


class InsoleSource(Protocol):
    def read(self) -> Scan | None:
        """The newest scan (the same number again when nothing new was scanned)."""
        ...


def summarize(cells_kpa: FloatArray, layout: InsoleLayout) -> tuple[float, float, float, float]:
    """(Fz N, My N m, CoPx m, CoPy m): Fz = sum p A, CoP the pressure centroid,
    My = Fz * CoPx about the ankle axis (positive with the CoP in front)."""
    forces = cells_kpa * 1e3 * layout.cell_area_m2
    fz = float(forces.sum())
    if fz <= 1e-9:
        return 0.0, 0.0, 0.0, 0.0
    cop_x = float(forces @ layout.x_m) / fz
    cop_y = float(forces @ layout.y_m) / fz
    return fz, fz * cop_x, cop_x, cop_y


class SyntheticGaitSource:
    """A deterministic pressure blob rolling heel -> toe during 60 % stance.

    For running the sender without a simulated world (bring-up, tests).
    """

    def __init__(self, layout: InsoleLayout, rate_hz: float = 200.0, stride_s: float = 1.1,
                 peak_kpa: float = 150.0) -> None:
        self.layout = layout
        self.rate_hz = rate_hz
        self.stride_s = stride_s
        self.peak_kpa = peak_kpa
        self._t0 = time.monotonic()
        self._t0_ns = time.time_ns()

    def read(self) -> Scan | None:
        elapsed = time.monotonic() - self._t0
        number = int(elapsed * self.rate_hz)
        t_s = number / self.rate_hz
        phase = (t_s % self.stride_s) / self.stride_s
        return Scan(number, self._t0_ns + int(t_s * 1e9), self.cells_at(phase))

    def cells_at(self, phase: float) -> FloatArray:
        x, y = self.layout.x_m, self.layout.y_m
        if phase >= 0.6:
            return np.zeros_like(x)
        s = phase / 0.6
        x_min, x_max = float(x.min()), float(x.max())
        centre = x_min + s * (x_max - x_min)
        load = math.sin(math.pi * s) ** 0.5
        blob = np.exp(-((x - centre) ** 2) / (2 * 0.04**2) - y**2 / (2 * 0.03**2))
        return np.asarray(self.peak_kpa * load * blob, dtype=np.float64)


class ReplaySource:
    """Replays a recorded trial (``.npz`` with ``t_s`` [n] and ``cells_kpa`` [n, cells])."""

    def __init__(self, path: str | Path, loop: bool = True) -> None:
        path = Path(path)
        if not path.is_file():
            raise InsoleSenderError(f"replay file {path} does not exist")
        try:
            data = np.load(path)
            self.t_s = np.asarray(data["t_s"], dtype=np.float64)
            self.cells = np.asarray(data["cells_kpa"], dtype=np.float64)
        except (KeyError, ValueError, OSError) as exc:
            raise InsoleSenderError(f"replay file {path}: needs arrays t_s and cells_kpa ({exc})") from exc
        if self.cells.ndim != 2 or self.cells.shape[0] != self.t_s.shape[0] or self.t_s.size < 2:
            raise InsoleSenderError(f"replay file {path}: t_s {self.t_s.shape} and cells_kpa "
                                    f"{self.cells.shape} do not match")
        self.loop = loop
        self._t0 = time.monotonic()
        self._t0_ns = time.time_ns()

    def read(self) -> Scan | None:
        elapsed = time.monotonic() - self._t0
        span = float(self.t_s[-1] - self.t_s[0])
        if elapsed > span and not self.loop:
            return None
        laps, within = divmod(elapsed, span)
        index = int(np.searchsorted(self.t_s - self.t_s[0], within, side="right") - 1)
        number = int(laps) * len(self.t_s) + index
        t_ns = self._t0_ns + int((laps * span + self.t_s[index] - self.t_s[0]) * 1e9)
        return Scan(number, t_ns, self.cells[index])


class InsoleSender:
    """Sends one INSL frame per new scan at ``rate_hz`` to ``target``.

    A fault channel (emulated mode) may drop, corrupt, delay, reorder or
    duplicate datagrams, raise the fault flag, go silent, or freeze the stream.
    """

    def __init__(self, target: tuple[str, int], source: InsoleSource, layout: InsoleLayout,
                 rate_hz: float = 200.0, full_scale_kpa: float = 206.8, clock_synced: bool = True,
                 faults: FaultChannel | None = None, poll_factor: float = 1.0,
                 key: bytes | None = None) -> None:
        if not 1.0 <= rate_hz <= 2000.0:
            raise InsoleSenderError(f"rate_hz {rate_hz} outside 1..2000")
        self.target = target
        self.source = source
        self.layout = layout
        self.rate_hz = rate_hz
        #: Polls per scan period; > 1 when the source has its own scan clock, so
        #: no scan is skipped by timer jitter (each scan is still sent once).
        self.poll_factor = poll_factor
        self.full_scale_kpa = full_scale_kpa
        self.clock_synced = clock_synced
        self.faults = faults
        if key is not None and len(key) < codec.MIN_KEY_BYTES:
            raise InsoleSenderError(f"HMAC key of {len(key)} bytes, at least {codec.MIN_KEY_BYTES} needed")
        #: HMAC-SHA256 key: each frame is signed before it leaves (faults act on the wire).
        self.key = key
        self._sock = open_udp_sender()
        self.link = self._link = FaultyLink(faults, self._transmit) if faults is not None else None
        self._seq = 0
        self._last_scan = -1
        self._last_datagram: bytes | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0

    def _transmit(self, datagram: bytes) -> None:
        try:
            self._sock.sendto(datagram, self.target)
            self.sent += 1
        except OSError as exc:  # nobody listening yet: keep sending
            log.debug("insole sender: %s", exc)

    def step(self) -> None:
        """Send the newest scan if it is new (one call per sender period)."""
        states = self.faults.states() if self.faults is not None else frozenset()
        if self._link is not None:
            self._link.flush()
        if FaultKind.DISCONNECT in states:
            return
        if FaultKind.STALE in states and self._last_datagram is not None:
            self._send(self._last_datagram)  # frozen stream: the same frame again
            return
        scan = self.source.read()
        if scan is None or scan.number == self._last_scan:
            return
        self._last_scan = scan.number
        datagram = codec.encode(self._packet(scan, FaultKind.DEVICE_FAULT in states))
        if self.key is not None:
            datagram = codec.sign(datagram, self.key)
        self._last_datagram = datagram
        self._send(datagram)

    def _send(self, datagram: bytes) -> None:
        if self._link is not None:
            self._link.send(datagram)
        else:
            self._transmit(datagram)

    def _packet(self, scan: Scan, fault: bool) -> codec.InsolePacket:
        cells = np.clip(scan.cells_kpa, 0.0, self.full_scale_kpa)
        flags = codec.FLAG_CLOCK_SYNCED if self.clock_synced else 0
        if np.any(scan.cells_kpa >= self.full_scale_kpa):
            flags |= codec.FLAG_SATURATED
        if fault:
            flags |= codec.FLAG_FAULT
        self._seq += 1
        fz, my, cop_x, cop_y = summarize(cells, self.layout)
        return codec.InsolePacket(self._seq, scan.t_sample_ns, time.time_ns(), flags, cells,
                                  fz, my, cop_x, cop_y)

    def run(self, duration_s: float | None = None) -> None:
        """Send at ``rate_hz`` on absolute deadlines until stopped or ``duration_s``."""
        period = 1.0 / (self.rate_hz * self.poll_factor)
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            if duration_s is not None and time.monotonic() - t0 >= duration_s:
                break
            self.step()
            k += 1
            delay = t0 + k * period - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -10 * period:
                k = int((time.monotonic() - t0) / period)  # fell far behind: skip, do not burst

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self.run, name="insole-sender", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None
        self._sock.close()


def insole_sender_main(target_host: str, target_port: int, source: str = "simulated",
                       rate_hz: float = 200.0, duration_s: float | None = None,
                       replay_path: str | None = None,
                       geometry: InsoleGeometry | None = None, hmac_key_file: str | None = None,
                       hmac_key_env: str | None = None) -> int:
    """Entry of ``prosthesis insole-sender``: send until interrupted or ``duration_s``.

    ``hmac_key_file`` / ``hmac_key_env``: sign every frame with the key the receiver
    has (hex text in a file or an environment variable). Returns the number of frames sent.
    """
    try:
        key = codec.load_key(hmac_key_file, hmac_key_env)
    except codec.KeyLoadError as exc:
        raise InsoleSenderError(str(exc)) from exc
    layout = insole_layout(geometry or InsoleGeometry())
    src: InsoleSource
    if source == "simulated":
        src = SyntheticGaitSource(layout, rate_hz)
    elif source == "replay":
        if not replay_path:
            raise InsoleSenderError("source 'replay' needs replay_path (an .npz of a recorded trial)")
        src = ReplaySource(replay_path)
    else:
        raise InsoleSenderError(f"unknown insole source '{source}' (known: simulated, replay)")
    sender = InsoleSender((target_host, target_port), src, layout, rate_hz, key=key)
    log.info("insole sender: %s -> %s:%d at %.0f Hz%s", source, target_host, target_port, rate_hz,
             " (HMAC-SHA256)" if key is not None else "")
    try:
        sender.run(duration_s)
    except KeyboardInterrupt:
        pass
    finally:
        sender.stop()
    return sender.sent
