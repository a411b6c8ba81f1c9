"""The emulated devices in their own process, like real hardware.

The simulated world costs about a third of a core in real time; together
with the emulators it does not fit beside the control loop under one GIL
(measured: the world fell 0.5 s behind and the loop was late by tens of ms).
So ``hal.mode: emulated`` runs world + emulators in a child process and the
real drivers reach them over transports that cross processes: SLCAN over a
pseudo-terminal for each CAN bus (python-can ``slcan`` on the driver side,
:class:`SlcanGateway` here), the Yost protocol over a pseudo-terminal, INSL
over UDP on 127.0.0.1. World events, fault events and ground truth come back
over a pipe (:class:`EmulatorProcess` is the HAL's ``world``).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import time
from multiprocessing.connection import Connection
from typing import Any

log = logging.getLogger(__name__)
_REPORT_PERIOD_S = 0.01


class EmulatorProcessError(RuntimeError):
    """The emulator process failed to start or answer (says which step)."""


def _child(conn: Connection, config_json: str, layout: dict[str, Any]) -> None:
    import sys

    from framework.config.models import RunConfig
    from framework.insole import insole_layout
    from framework.insole_sender import InsoleSender
    from hal.codecs.cia402 import TorqueScale
    from hal.emulators.cia402_drive import Cia402DriveEmulator
    from hal.emulators.insole import WorldInsoleSource
    from hal.emulators.slcan_gateway import SlcanGateway
    from hal.emulators.sri_loadcell import SriLoadCellEmulator
    from hal.emulators.world import LockedWorld, RealTimeWorld
    from hal.emulators.yost import YostEmulator
    from hal.faults import FaultPlan, FaultPlanConfig
    from hal.sim.world import SimWorld
    from hal.transports.can_bus import CanBusConfig

    sys.setswitchinterval(0.001)  # emulator threads answer the bus within ~1 ms, not 5
    config = RunConfig.model_validate_json(config_json)
    plan = FaultPlan(FaultPlanConfig.model_validate(config.hal.faults))
    world = LockedWorld(SimWorld.from_config(config))
    runner = RealTimeWorld(world)
    drive_can = CanBusConfig(interface="virtual", channel="drives")
    cell_can = CanBusConfig(interface="virtual", channel="load_cell")
    gateways = [SlcanGateway(drive_can), SlcanGateway(cell_can)]
    emulators: list[Any] = []
    for joint, node_id in layout["drives"].items():
        spec = getattr(config.device.joints, joint)
        scale = TorqueScale(spec.rated_torque_mnm, spec.gear_ratio, spec.efficiency,
                            spec.encoder_counts_per_rev)
        emulators.append(Cia402DriveEmulator(world, joint, node_id, drive_can, scale, plan.channel(joint)))
    c = layout["load_cell"]
    emulators.append(SriLoadCellEmulator(world, cell_can, c["layout"], c["request_id"], c["data_id"],
                                         bytes(c["request"]), bytes(c["stream_start"]),
                                         bytes(c["stream_stop"]), faults=plan.channel("load_cell")))
    yost = YostEmulator(world, plan.channel("imu"))
    emulators.append(yost)
    geometry = config.device.foot.insole
    emulators.append(InsoleSender(("127.0.0.1", layout["insole_port"]), WorldInsoleSource(world),
                                  insole_layout(geometry), config.sim.sensors.insole.scan_rate_hz,
                                  geometry.full_scale_kpa, faults=plan.channel("insole"),
                                  poll_factor=4.0))
    conn.send({"drives": gateways[0].port, "load_cell": gateways[1].port, "imu": yost.port})
    if conn.recv() != "start":
        return
    for gateway in gateways:
        gateway.start()
    for emulator in emulators:
        emulator.start()
    plan.restart_clock()
    runner.start()
    conn.send("started")
    inner = world.inner
    try:
        while not conn.poll(_REPORT_PERIOD_S):
            events = plan.drain_events() + inner.drain_events()
            conn.send(("report", events, inner.truth(), runner.max_lag_s))
    finally:
        for part in [runner, *reversed(emulators), *gateways]:
            try:
                part.stop()
            except Exception as exc:  # stopping must reach every part
                log.warning("emulator process: stop failed: %s", exc)
        stats = {e.joint: {"syncs": e.syncs, "max_heartbeat_gap_s": e.max_heartbeat_gap_s}
                 for e in emulators if isinstance(e, Cia402DriveEmulator)}
        conn.send(("stopped", plan.injected(), stats))


class EmulatorProcess:
    """Parent side: spawn, hand out transport paths, relay events and truth."""

    def __init__(self, config: Any, layout: dict[str, Any], timeout_s: float = 30.0) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child_conn = ctx.Pipe()
        self.process = ctx.Process(target=_child, args=(child_conn, config.model_dump_json(), layout),
                                   name="prosthesis-emulators", daemon=True)
        self.process.start()
        self.timeout_s = timeout_s
        self.ports: dict[str, str] = self._expect(dict, "report its transports")
        self._events: list[tuple[str, str]] = []
        self._truth: dict[str, Any] | None = None
        self.world_lag_s = 0.0
        self.injected: dict[str, dict[str, int]] = {}
        self.emulator_stats: dict[str, dict[str, float]] = {}
        self._started = False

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

    def start(self) -> None:
        if self._started:
            return
        self._conn.send("start")
        self._expect(str, "start its emulators")
        self._started = True

    def stop(self) -> None:
        if not self.process.is_alive():
            return
        try:
            self._conn.send("stop")
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and self._conn.poll(0.5):
                message = self._conn.recv()
                if isinstance(message, tuple) and message[0] == "stopped":
                    self.injected, self.emulator_stats = message[1], message[2]
                    break
                self._absorb(message)
        except (OSError, EOFError):
            pass
        self.process.join(3.0)
        if self.process.is_alive():
            self.process.kill()

    def _absorb(self, message: Any) -> None:
        if isinstance(message, tuple) and message[0] == "report":
            self._events += message[1]
            self._truth = message[2]
            self.world_lag_s = message[3]

    def _drain(self) -> None:
        try:
            while self._conn.poll(0):
                self._absorb(self._conn.recv())
        except (OSError, EOFError):
            pass

    def truth(self) -> dict[str, Any] | None:
        """The world's latest truth snapshot (<= 10 ms old: reported by the child)."""
        self._drain()
        return self._truth

    def drain_events(self) -> list[tuple[str, str]]:
        self._drain()
        events, self._events = self._events, []
        return events
