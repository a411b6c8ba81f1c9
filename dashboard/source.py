"""Follows the control loop's telemetry ring and builds whole display frames.

The source attaches to the ring (retrying while the loop is not up), reads
every new tick each frame, keeps decimated plot history, loop and device
health, the CoP path of the current stance and recent events. ``poll``
returns an immutable :class:`Frame`; consumers only ever see whole frames.
"""

from __future__ import annotations

import collections
import contextlib
import enum
import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from framework.config.models import RunConfig
from framework.telemetry import RingError, TelemetryReader, decode_event
from framework.telemetry.metadata import RunMetadata
from framework.telemetry.ring import pid_alive

log = logging.getLogger(__name__)

#: Plot series kept in the history: name -> (tick field, index or None).
SERIES: dict[str, tuple[str, int | None]] = {
    "knee_cmd_nm": ("torque_cmd_nm", 0), "ankle_cmd_nm": ("torque_cmd_nm", 1),
    "knee_ctrl_nm": ("torque_ctrl_nm", 0), "ankle_ctrl_nm": ("torque_ctrl_nm", 1),
    "knee_rad": ("joint_pos_rad", 0), "ankle_rad": ("joint_pos_rad", 1),
    "knee_des_rad": ("desired_rad", 0), "ankle_des_rad": ("desired_rad", 1),
    "clf_v": ("clf_v", None), "clf_vdot": ("clf_vdot", None),
    "clf_bound": ("clf_bound", None), "delta": ("delta", None),
    "qp_status": ("qp_status", None), "solve_us": ("solve_us", None),
    "phase": ("phase", None), "domain": ("domain", None), "contact_domain": ("contact_domain", None),
    "lateness_us": ("lateness_us", None),
}
#: A stance is where the insole carries more than this (N).
CONTACT_FZ_N = 20.0


class LoopStatus(enum.StrEnum):
    WAITING = "waiting"   # no ring yet: the loop has not started
    LIVE = "live"
    GONE = "gone"         # the ring's producer stopped or died


@dataclass(frozen=True)
class LoopHealth:
    rate_hz: float = float("nan")
    lateness_p99_us: float = float("nan")
    overruns: int = 0


@dataclass(frozen=True)
class DeviceState:
    name: str
    health: int
    age_ms: float
    lost: int
    rate_hz: float


@dataclass(frozen=True)
class Frame:
    """One atomic snapshot for every view (viser, REST, WebSocket)."""

    number: int
    status: LoopStatus
    wall_ns: int
    tick: np.ndarray | None
    history: dict[str, np.ndarray]
    loop: LoopHealth
    devices: tuple[DeviceState, ...]
    cop_path: np.ndarray
    events: tuple[dict[str, Any], ...]
    new_events: tuple[dict[str, Any], ...]
    metadata: dict[str, Any] = field(default_factory=dict)
    lost_ticks: int = 0
    #: standing alerts for the operator (kind -> detail), e.g. the recorder was lost
    alerts: dict[str, str] = field(default_factory=dict)


#: Events that stay on screen as a banner until the run ends.
ALERT_KINDS = frozenset({"recorder_lost", "recorder_unavailable"})


class History:
    """Fixed-length plot history, sampled on the loop clock at ``hz``."""

    def __init__(self, window_s: float, hz: float) -> None:
        self.size = max(2, round(window_s * hz))
        self.period_s = 1.0 / hz
        self._t = np.full(self.size, np.nan)
        self._cols = {name: np.full(self.size, np.nan) for name in SERIES}
        self._n = 0
        self._next_t = -np.inf

    def add(self, ticks: np.ndarray) -> None:
        if ticks.size == 0:
            return
        t = ticks["t_s"]
        if t[0] < self._next_t - 10 * self.period_s:  # clock went back: a new run
            self._next_t = -np.inf
        picks = self._pick(t)
        for i in picks:
            slot = self._n % self.size
            self._t[slot] = t[i]
            rec = ticks[i]
            for name, (fname, idx) in SERIES.items():
                value = rec[fname] if idx is None else rec[fname][idx]
                self._cols[name][slot] = float(value)
            self._n += 1

    def _pick(self, t: np.ndarray) -> list[int]:
        picks = []
        for i, ti in enumerate(t):
            if ti >= self._next_t - 1e-9 * self.period_s:  # float grid: allow rounding
                picks.append(i)
                base = ti if self._next_t == -np.inf else self._next_t
                self._next_t = max(base + self.period_s, ti)
        return picks

    def snapshot(self) -> dict[str, np.ndarray]:
        n = min(self._n, self.size)
        order = (np.arange(self._n - n, self._n) % self.size)
        out = {"t_s": self._t[order].copy()}
        out.update({name: col[order].copy() for name, col in self._cols.items()})
        return out


class RateWindow:
    """Rates, lateness and per-device sequence growth over the last second of wall time."""

    def __init__(self, span_s: float = 1.0) -> None:
        self.span_ns = int(span_s * 1e9)
        self._wall: collections.deque[np.ndarray] = collections.deque()
        self._late: collections.deque[np.ndarray] = collections.deque()
        self._seq: collections.deque[tuple[int, np.ndarray]] = collections.deque()

    def add(self, ticks: np.ndarray) -> None:
        if ticks.size == 0:
            return
        self._wall.append(ticks["wall_ns"].copy())
        self._late.append(ticks["lateness_us"].astype(np.float64))
        self._seq.append((int(ticks["wall_ns"][-1]), ticks["sensor_seq"][-1].copy()))
        newest = int(ticks["wall_ns"][-1])
        while self._wall and int(self._wall[0][-1]) < newest - self.span_ns:
            self._wall.popleft()
            self._late.popleft()
        while len(self._seq) > 2 and self._seq[0][0] < newest - self.span_ns:
            self._seq.popleft()

    def loop(self, overruns: int) -> LoopHealth:
        if not self._wall:
            return LoopHealth(overruns=overruns)
        wall = np.concatenate(self._wall)
        late = np.concatenate(self._late)
        span = (wall[-1] - wall[0]) * 1e-9
        rate = (wall.size - 1) / span if span > 0 else float("nan")
        return LoopHealth(rate, float(np.percentile(late, 99)), overruns)

    def input_rates(self) -> np.ndarray:
        """Samples per second of each sensor input (``INPUTS`` order)."""
        if len(self._seq) < 2:
            return np.full(4, np.nan)
        (w0, s0), (w1, s1) = self._seq[0], self._seq[-1]
        dt = (w1 - w0) * 1e-9
        return (s1 - s0) / dt if dt > 0 else np.full(4, np.nan)


class CopPath:
    """CoP points of the current (or last) stance."""

    def __init__(self, max_points: int = 400) -> None:
        self.max_points = max_points
        self._points: list[tuple[float, float]] = []
        self._in_stance = False

    def add(self, ticks: np.ndarray, every: int) -> None:
        fz = ticks["insole_fz_n"]
        cop = ticks["insole_cop_m"]
        for i in range(0, ticks.size, max(1, every)):
            loaded = bool(fz[i] > CONTACT_FZ_N) and bool(np.all(np.isfinite(cop[i])))
            if loaded and not self._in_stance:
                self._points = []  # a new stance starts a new path
            self._in_stance = loaded
            if loaded and len(self._points) < self.max_points:
                self._points.append((float(cop[i][0]), float(cop[i][1])))

    def array(self) -> np.ndarray:
        return np.array(self._points, dtype=np.float64).reshape(-1, 2)


class TelemetrySource:
    """Owned by one thread (the frame pump); others read :attr:`frame`."""

    def __init__(self, config: RunConfig, max_events: int = 200) -> None:
        self.config = config
        self.name = config.telemetry.name
        dash = config.dashboard
        self._retry_s = dash.attach_retry_s
        self._gone_after_s = dash.loop_gone_after_s
        self._plot_window_s = dash.plot_window_s
        self._plot_hz = dash.plot_hz
        self._reader: TelemetryReader | None = None
        self._next_attach = 0.0
        self._ever_attached = False
        self._reset_buffers()
        self._events: collections.deque[dict[str, Any]] = collections.deque(maxlen=max_events)
        self._number = 0
        self.frame: Frame = self._build(LoopStatus.WAITING, [])

    def _reset_buffers(self) -> None:
        self._history = History(self._plot_window_s, self._plot_hz)
        self._rates = RateWindow()
        self._cop = CopPath()
        self._latest: np.ndarray | None = None
        self._next_tick = 0
        self._next_event = 0
        self._last_new = time.monotonic()
        self._lost = 0
        self._alerts: dict[str, str] = {}
        self._blind_code = self.config.trial.study_code
        self._secret_names: list[str] = []
        if self._blind_code:
            from framework.clinic.blinding import secret_names

            self._secret_names = secret_names(self.config)
        self._metadata: dict[str, Any] = {}
        self._run = RunMetadata()

    # -- attaching ---------------------------------------------------------
    def _try_attach(self, now: float) -> None:
        if now < self._next_attach:
            return
        self._next_attach = now + self._retry_s
        try:
            reader = TelemetryReader(self.name)
        except RingError:
            return
        if not reader.ticks.producer_alive:
            reader.close()  # a segment left by a dead run
            return
        try:
            metadata = reader.metadata
        except RingError as exc:  # written over by another process: the ticks still count
            log.warning("%s; showing the run without its metadata", exc)
            metadata = {}
        self._reset_buffers()
        self._reader = reader
        self._ever_attached = True
        self._metadata = metadata
        if self._blind_code:  # a blinded study block: the loop's names never reach a view
            from framework.clinic.blinding import blind_ring

            self._metadata = blind_ring(self._metadata, self._blind_code)
        self._run = RunMetadata.from_dict(self._metadata)
        rate = float(self._run.rate_hz or self.config.scheduler.rate_hz)
        backlog = int(min(reader.ticks.capacity, self._plot_window_s * rate))
        self._next_tick = max(0, reader.ticks.write_seq - backlog)
        self._next_event = max(0, reader.events.write_seq - (self._events.maxlen or 200))
        self._last_new = now
        log.info("attached to telemetry ring '%s' (producer pid %d)", self.name,
                 reader.ticks.producer_pid)

    def _detach(self) -> None:
        if self._reader is not None:
            with contextlib.suppress(Exception):
                self._reader.close()
        self._reader = None
        self._next_attach = 0.0

    # -- polling -----------------------------------------------------------
    def poll(self) -> Frame:
        now = time.monotonic()
        if self._reader is None:
            self._try_attach(now)
        new_events: list[dict[str, Any]] = []
        if self._reader is None:
            status = LoopStatus.GONE if self._ever_attached else LoopStatus.WAITING
        else:
            status = self._read(now, new_events)
        self.frame = self._build(status, new_events)
        return self.frame

    def _read(self, now: float, new_events: list[dict[str, Any]]) -> LoopStatus:
        reader = self._reader
        assert reader is not None
        if reader.ticks.write_seq < self._next_tick:  # ring was recreated under us
            self._detach()
            return LoopStatus.GONE
        result = reader.ticks.read(self._next_tick, max_records=reader.ticks.capacity)
        self._next_tick = result.next_seq
        self._lost += len(result.lost)
        ticks = result.records
        if ticks.size:
            self._last_new = now
            self._latest = ticks[-1].copy()
            self._history.add(ticks)
            self._rates.add(ticks)
            rate = float(self._run.rate_hz or self.config.scheduler.rate_hz)
            self._cop.add(ticks, every=max(1, round(rate / self._plot_hz)))
        events = reader.events.read(self._next_event, max_records=512)
        self._next_event = events.next_seq
        for rec in events.records:
            decoded = decode_event(rec)
            if self._blind_code:
                from framework.clinic.blinding import blind_event

                decoded = blind_event(decoded, self._secret_names, self._blind_code)
            self._events.append(decoded)
            new_events.append(decoded)
            if decoded["kind"] in ALERT_KINDS:
                self._alerts[decoded["kind"]] = decoded["detail"]
        closed = reader.ticks.producer_closed
        dead = not pid_alive(reader.ticks.producer_pid)
        if closed or dead or now - self._last_new > self._gone_after_s:
            self._detach()
            return LoopStatus.GONE
        return LoopStatus.LIVE

    def _build(self, status: LoopStatus, new_events: list[dict[str, Any]]) -> Frame:
        self._number += 1
        overruns = int(self._latest["overruns"]) if self._latest is not None else 0
        return Frame(
            number=self._number, status=status, wall_ns=time.time_ns(),
            tick=self._latest, history=self._history.snapshot(),
            loop=self._rates.loop(overruns), devices=self._devices(),
            cop_path=self._cop.array(), events=tuple(self._events),
            new_events=tuple(new_events), metadata=dict(self._metadata), lost_ticks=self._lost,
            alerts=dict(self._alerts),
        )

    def _devices(self) -> tuple[DeviceState, ...]:
        tick = self._latest
        if tick is None:
            return ()
        names = self._run.devices
        rates = self._rates.input_rates()
        inputs = self._run.device_inputs
        out = []
        for i, health in enumerate(tick["device_health"]):
            if int(health) == 255:
                continue
            name = names[i] if i < len(names) else f"device{i}"
            kind = inputs[i] if i < len(inputs) else _device_kind(name)
            rate = float(rates[_INPUT_INDEX[kind]]) if kind in _INPUT_INDEX else float("nan")
            out.append(DeviceState(name, int(health), float(tick["device_age_ms"][i]),
                                   int(tick["device_lost"][i]), rate))
        return tuple(out)

    def close(self) -> None:
        self._detach()


_INPUT_INDEX = {"joints": 0, "load_cell": 1, "insole": 2, "imu": 3}


def _device_kind(name: str) -> str | None:
    """Guess a device's input kind from its name (``knee_drive`` -> joints)."""
    lowered = name.lower()
    if lowered in _INPUT_INDEX:
        return lowered
    for kind, words in (("joints", ("knee", "ankle", "drive", "joint", "actuator")),
                        ("load_cell", ("load", "cell", "ft")), ("insole", ("insole",)),
                        ("imu", ("imu",))):
        if any(w in lowered for w in words):
            return kind
    return None
