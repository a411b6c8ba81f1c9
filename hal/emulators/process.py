"""The emulated devices in their own process, like real hardware.

The simulated world costs about a third of a core in real time; together
with the emulators it does not fit beside the control loop under one GIL
(measured: the world fell 0.5 s behind and the loop was late by tens of ms).
So ``hal.mode: emulated`` runs world + emulators in a child process and the
real drivers reach them over transports that cross processes: SLCAN for each
CAN bus (:class:`hal.transports.slcan.SlcanBus` on the driver side,
:class:`SlcanGateway` here) and the Yost byte stream, each over TCP on
127.0.0.1 or a pseudo-terminal (``layout["link"]``; see
:mod:`hal.transports.stream_link` for why TCP is the default), INSL over UDP
on 127.0.0.1. Timed device work runs on one :class:`DeviceClock`. World events, fault events and ground truth come back
over a pipe (:class:`EmulatorProcess` is the HAL's ``world``).
"""

from __future__ import annotations

import gc
import logging
import math
import multiprocessing as mp
import os
import select
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from framework.services import ServiceBase, ServiceEvent, StopRequest, TruthSample
from hal.emulators.layout import EmulatorLayout, EmulatorPorts
from hal.errors import HalError

log = logging.getLogger(__name__)
_REPORT_PERIOD_S = 0.01
#: World events the record does not take from here (the estimator finds its own gait events).
_GAIT_EVENTS = frozenset({"foot_strike", "lift_off"})
SERVICE_NAME = "emulators"


class EmulatorProcessError(HalError):
    """The emulator process failed to start or answer (says which step)."""


def truth_sample(truth: Any) -> TruthSample | None:
    """The world's truth as the typed sample (child side; a dict from ``SimWorld.truth``)."""
    if truth is None or isinstance(truth, TruthSample):
        return truth

    def vec(key: str, n: int) -> np.ndarray:
        value = truth.get(key)
        return np.full(n, math.nan) if value is None else np.asarray(value, dtype=np.float64)[:n]

    return TruthSample(float(truth.get("t_s", math.nan)), vec("q", 5), vec("qd", 5), vec("ground", 3),
                       vec("socket_wrench", 3), float(truth.get("cop_x_m", math.nan)))


def _apply_priority(config: Any) -> str:
    """SCHED_FIFO for the emulated devices when the loop runs real-time, at the
    loop's priority: real devices have their own processors, so here neither side
    may wait behind the other or behind other jobs on the machine (measured: one
    below the loop, the device clock ran late twice as often). Threads started
    later inherit it. Returns what was done, for the log."""
    priority = config.scheduler.rt.priority
    if priority is None:
        return "default scheduling"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return f"SCHED_FIFO refused: {exc}"
    return f"SCHED_FIFO {priority}"


def _aligned(world: Any, prefix: str, margin: float) -> tuple[float, float | None]:
    """(period, a world instant ``margin`` periods after one of the world's samples
    becomes readable) for the ``imu`` / ``insole`` sample clock, when the world has one."""
    period = getattr(world, f"{prefix}_period", None)
    phase = getattr(world, f"{prefix}_phase", None)
    if period is None or phase is None:
        return 0.0, None
    delay = float(getattr(world.sim.sensors, prefix).delay_s) if hasattr(world, "sim") else 0.0
    return float(period), float(phase) + delay + margin * float(period)


def _child(conn: Connection, config_json: str, layout_json: str) -> None:
    import sys

    from framework.config.models import RunConfig
    from framework.insole import insole_layout
    from hal.codecs import insole_udp as insl
    from hal.codecs.cia402 import TorqueScale
    from hal.emulators.cia402_drive import Cia402DriveEmulator
    from hal.emulators.clock import DeviceClock
    from hal.emulators.insole import WorldInsoleSource
    from hal.emulators.slcan_gateway import SlcanGateway
    from hal.emulators.sri_loadcell import SriLoadCellEmulator
    from hal.emulators.world import LockedWorld
    from hal.emulators.yost import YostEmulator
    from hal.faults import FaultPlan, FaultPlanConfig
    from hal.insole_sender import InsoleSender
    from hal.sim.world import SimWorld
    from hal.transports.can_bus import CanBusConfig

    sys.setswitchinterval(0.001)  # emulator threads answer the bus within ~1 ms, not 5
    config = RunConfig.model_validate_json(config_json)
    layout = EmulatorLayout.model_validate_json(layout_json)
    log.info("emulator process: %s", _apply_priority(config))
    plan = FaultPlan(FaultPlanConfig.model_validate(config.hal.faults))
    sim_world = SimWorld.from_config(config)
    world = LockedWorld(sim_world)
    clock = DeviceClock(world)
    drive_can = CanBusConfig(interface="slcan_gateway", channel="drives")
    cell_can = CanBusConfig(interface="slcan_gateway", channel="load_cell")
    link = layout.link
    gateways = [SlcanGateway(drive_can, layout.can_link), SlcanGateway(cell_can, layout.can_link)]
    emulators: list[Any] = []
    for joint, node_id in layout.drives.items():
        spec = getattr(config.device.joints, joint)
        scale = TorqueScale(spec.rated_torque_mnm, spec.gear_ratio, spec.efficiency,
                            spec.encoder_counts_per_rev)
        emulators.append(Cia402DriveEmulator(world, joint, node_id, drive_can, scale, plan.channel(joint),
                                             bus=gateways[0].bus))
    c = layout.load_cell
    emulators.append(SriLoadCellEmulator(world, cell_can, c.layout, c.request_id, c.data_id,
                                         bytes(c.request), bytes(c.stream_start),
                                         bytes(c.stream_stop), faults=plan.channel("load_cell"),
                                         bus=gateways[1].bus))
    yost = YostEmulator(world, plan.channel("imu"), link, clock=clock,
                        align_world_s=_aligned(sim_world, "imu", 0.25)[1])
    emulators.append(yost)
    geometry = config.device.foot.insole
    rate = config.sim.sensors.insole.scan_rate_hz
    key = insl.load_key(layout.insole_hmac_key_file, layout.insole_hmac_key_env)
    sender = InsoleSender(("127.0.0.1", layout.insole_port), WorldInsoleSource(world),
                          insole_layout(geometry), rate, geometry.full_scale_kpa,
                          faults=plan.channel("insole"), key=key)
    clock.every("insole", 1.0 / rate, sender.step, _aligned(sim_world, "insole", 0.1)[1])
    conn.send(EmulatorPorts(drives=gateways[0].port, load_cell=gateways[1].port,
                            imu=yost.port).model_dump_json())
    if conn.recv() != "start":
        return
    # Set-up garbage out of the collector's way: a full collection over the world's
    # objects mid-run costs milliseconds on the device clock.
    gc.collect()
    gc.freeze()
    for gateway in gateways:
        gateway.start()
    for emulator in emulators:
        emulator.start()
    plan.restart_clock()
    clock.start()
    conn.send("started")
    try:
        while not conn.poll(_REPORT_PERIOD_S):
            events = plan.drain_events() + sim_world.drain_events()
            conn.send(("report", events, truth_sample(sim_world.truth()), clock.world_lag_s))
    finally:
        for part in [clock, sender, *reversed(emulators), *gateways]:
            try:
                part.stop()
            except Exception as exc:  # stopping must reach every part
                log.warning("emulator process: stop failed: %s", exc)
        stats: dict[str, Any] = {e.joint: {"syncs": e.syncs, "max_heartbeat_gap_s": e.max_heartbeat_gap_s}
                                 for e in emulators if isinstance(e, Cia402DriveEmulator)}
        stats["device_clock"] = clock.stats()
        stats["gateways"] = {name: {"frames_in": g.frames_in, "frames_out": g.frames_out,
                                    "max_read_gap_s": g.max_read_gap_s, "max_dispatch_s": g.max_dispatch_s}
                             for name, g in zip(("drives", "load_cell"), gateways, strict=True)}
        stats["imu"] = {"packets": yost.packets_sent, "repeats_skipped": yost.repeats_skipped}
        stats["insole"] = {"sent": sender.sent}
        conn.send(("stopped", plan.injected(), stats))


class EmulatorProcess(ServiceBase):
    """Parent side: spawn, hand out transport addresses, relay events and truth.

    No thread in the loop's process: :meth:`step` (once per tick, after the write)
    takes what the child has reported, without waiting (a report every 10 ms, at
    most ``max_reports_per_step`` per tick), and keeps the newest truth and the
    pending events and stop requests. :meth:`stop` reads the pipe itself until the
    child's last report.
    """

    name = SERVICE_NAME

    #: reports taken per step at most (one arrives every 10 ms; a backlog after start-up
    #: is worked off over a few ticks)
    max_reports_per_step = 4

    def __init__(self, config: Any, layout: EmulatorLayout, timeout_s: float = 30.0) -> None:
        super().__init__()
        ctx = mp.get_context("spawn")
        self._conn, child_conn = ctx.Pipe()
        self.process = ctx.Process(target=_child, args=(child_conn, config.model_dump_json(),
                                                        layout.model_dump_json()),
                                   name="prosthesis-emulators", daemon=True)
        self.process.start()
        self.timeout_s = timeout_s
        try:
            self.ports = EmulatorPorts.model_validate_json(self._expect(str, "report its transports"))
        except ValueError as exc:
            self.process.kill()
            raise EmulatorProcessError(f"emulator process: bad transport report: {exc}") from exc
        self._truth: TruthSample | None = None
        self.world_lag_s = 0.0
        self.max_world_lag_s = 0.0
        self.injected: dict[str, dict[str, int]] = {}
        self.emulator_stats: dict[str, Any] = {}
        self._started = False
        self._stopping = False
        self._pipe_open = True
        self.bad_reports = 0
        self._stopped = threading.Event()
        # one poll(2) on the pipe per tick (Connection.poll builds a selector per call)
        self._poller = select.poll()
        self._poller.register(self._conn.fileno(), select.POLLIN)

    def _expect(self, kind: type, what: str) -> Any:
        deadline = time.monotonic() + self.timeout_s
        while not self._conn.poll(0.1):
            if not self.process.is_alive():
                raise EmulatorProcessError(f"emulator process exited (code {self.process.exitcode}) "
                                           f"before it could {what}")
            if time.monotonic() > deadline:
                self.process.kill()
                raise EmulatorProcessError(f"emulator process did not {what} within {self.timeout_s} s")
        message = self._conn.recv()
        if not isinstance(message, kind):
            raise EmulatorProcessError(f"emulator process: expected {kind.__name__}, got {message!r}")
        return message

    # --- Service --------------------------------------------------------------------
    def start(self) -> None:
        if self._started:
            return
        self._conn.send("start")
        self._expect(str, "start its emulators")
        self._started = True

    def stop(self) -> None:
        self._stopping = True
        if not self.process.is_alive():
            self._pipe_open = False
            return
        try:
            self._conn.send("stop")
            deadline = time.monotonic() + 5.0
            # the reports in flight, then the child's statistics (it may be blocked
            # sending a report until this side reads)
            while self._started and self._pipe_open and not self._stopped.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    break
                if self._conn.poll(min(remaining, 0.05)):
                    self._take(self._conn.recv())
        except (OSError, EOFError):
            pass
        self._pipe_open = False
        self.process.join(3.0)
        if self.process.is_alive():
            self.process.kill()

    def step(self, t_next_s: float) -> None:
        """Take what the child has reported since the last tick, without waiting."""
        if not self._started or not self._pipe_open:
            return
        conn, ready = self._conn, self._poller.poll
        try:
            for _ in range(self.max_reports_per_step):
                if not ready(0):
                    return
                self._take(conn.recv())
                if not self._pipe_open:
                    return
        except (OSError, EOFError):
            self._lost()
        except Exception as exc:  # a report that does not unpickle: skip it, keep the run
            self.bad_reports += 1
            if self.bad_reports <= 5:
                log.warning("emulator process: bad report: %s: %s", type(exc).__name__, exc)

    def truth(self) -> TruthSample | None:
        """The world's latest truth (<= 10 ms old: reported by the child)."""
        return self._truth

    # the queues are filled and drained in the loop's thread only (step, drain): no lock
    def drain_events(self) -> list[ServiceEvent]:
        return super().drain_events() if self._events else []

    def drain_stop_requests(self) -> list[StopRequest]:
        return super().drain_stop_requests() if self._stops else []

    # --- the pipe -------------------------------------------------------------------
    def _take(self, message: Any) -> None:
        if isinstance(message, tuple) and message and message[0] == "stopped":
            self.injected, self.emulator_stats = message[1], message[2]
            self._stopped.set()
            self._pipe_open = False
            return
        self._absorb(message)

    def _lost(self) -> None:
        self._stopped.set()
        self._pipe_open = False
        if self._stopping:
            return
        # the exit code once the child is gone; never a long wait inside a tick
        self.process.join(0.02)
        self.request_stop("service_lost", f"emulator process exited (code {self.process.exitcode}): "
                          "the devices are gone")

    def _absorb(self, message: Any) -> None:
        if not (isinstance(message, tuple) and message[0] == "report"):
            return
        for kind, detail in message[1]:
            if kind == "fall":
                self.request_stop("fall", detail)
            elif kind not in _GAIT_EVENTS:
                self.emit(kind, detail)
        self._truth = message[2]
        self.world_lag_s = message[3]
        self.max_world_lag_s = max(self.max_world_lag_s, message[3])
