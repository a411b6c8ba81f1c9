"""HAL assembly for ``hal.mode: emulated`` and ``hal.mode: hardware``.

``emulated``: the real drivers over real transports, talking to emulators
driven by the simulated world in a child process
(:mod:`hal.emulators.process`): drives and load cell over SLCAN, the Yost
stream over a serial link (both TCP on 127.0.0.1 by default, see
``EMULATED_LINK``), the insole over UDP on 127.0.0.1. The HAL's ``world`` is
the :class:`EmulatorProcess` (no ``advance``: the loop's
``HardwareLayer.advance`` is a no-op, the world follows the wall clock).

``hardware``: each entry of ``hal.devices`` (name -> {type, params}) is loaded
from the ``prosthesis.devices`` entry-point group and built with
``cls.from_config(name, params, context)``.

Both stamp samples on the loop's clock (:class:`LoopClock`), which
:class:`ClockedHardwareLayer` aligns with the scheduler's ``t`` on every read.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from framework.config.models import RunConfig
from framework.registry import DEVICES, default_registry
from framework.services import ServiceEvent, ServiceSet, StopRequest, TruthSample
from framework.signals import SampleMeta, SensorFrame
from hal.drivers.base import DeviceContext
from hal.errors import HalConfigError
from hal.faults import FaultPlan, FaultPlanConfig
from hal.interfaces import Device, HardwareLayer, Imu, Insole, JointActuator, LoadCell
from hal.transports.can_bus import SLCAN_CHUNKED, CanBusConfig

log = logging.getLogger(__name__)
#: How the emulated SLCAN adapters and the Yost serial port reach the drivers:
#: "tcp" (127.0.0.1) or "pty". A pty's data waits on a normal-priority kernel
#: workqueue: on a loaded machine deliveries stalled 20-190 ms (drives seen as lost).
EMULATED_LINK = "tcp"


class HalBuildConfigError(HalConfigError):
    """``hal`` section cannot be built (names the device and the reason)."""


class LoopClock:
    """The loop's time base for device stamps: ``perf_counter() - origin``.

    The scheduler calls tick ``i`` at deadline ``start + i * period`` with
    ``t = i * period``; reads happen at or after the deadline, so the running
    minimum of ``perf_counter() - t`` over reads is ``start``.
    """

    def __init__(self) -> None:
        self.origin = time.perf_counter()
        self._aligned = False

    def __call__(self) -> float:
        return time.perf_counter() - self.origin

    def expect_start(self, period_s: float) -> None:
        """Called when the HAL has started: the scheduler's first deadline is one
        period from now, so re-base there and let the first read set it exactly."""
        self.origin = time.perf_counter() + period_s
        self._aligned = False

    def observe(self, loop_t_s: float) -> None:
        candidate = time.perf_counter() - loop_t_s
        if not self._aligned or candidate < self.origin:
            self.origin = candidate
            self._aligned = True


class LatencyLog:
    """Age of each new sample when the loop's snapshot first sees it (send ->
    snapshot latency on the loop clock), per device, in a fixed ring."""

    def __init__(self, capacity: int = 1 << 16) -> None:
        self.capacity = capacity
        self._ages: dict[str, np.ndarray] = {}
        self._counts: dict[str, int] = {}
        self._last_seq: dict[str, int] = {}

    def observe(self, name: str, meta: SampleMeta | None, now_s: float) -> None:
        if meta is None or self._last_seq.get(name) == meta.seq:
            return
        self._last_seq[name] = meta.seq
        ages = self._ages.get(name)
        if ages is None:
            ages = self._ages[name] = np.zeros(self.capacity)
            self._counts[name] = 0
        n = self._counts[name]
        ages[n % self.capacity] = now_s - meta.t_sample_s
        self._counts[name] = n + 1

    def report(self) -> dict[str, dict[str, float]]:
        """Per device: samples seen, p50 / p99 / max latency in ms."""
        out: dict[str, dict[str, float]] = {}
        for name, ages in self._ages.items():
            n = min(self._counts[name], self.capacity)
            if n == 0:
                continue
            values = ages[:n] * 1e3
            p50, p99 = np.percentile(values, [50, 99])
            out[name] = {"n": float(self._counts[name]), "p50_ms": round(float(p50), 2),
                         "p99_ms": round(float(p99), 2), "max_ms": round(float(values.max()), 2)}
        return out

    def summary_text(self) -> str:
        return "; ".join(f"{name} p50 {r['p50_ms']:.1f} p99 {r['p99_ms']:.1f} ms"
                         for name, r in self.report().items())


@dataclass
class ClockedHardwareLayer(HardwareLayer):
    """A HardwareLayer whose drivers stamp samples on :attr:`clock`.

    It also logs each device's latency (sample -> the loop's snapshot) and, as a
    ``device_latency`` event every ``latency_every_s`` of loop time and on the
    last tick of a run with a duration, reports p50 / p99 per device (the run
    summary's ``devices`` entries come from ``health()``, which has no latency field).
    """

    clock: LoopClock = field(default_factory=LoopClock)
    plan: FaultPlan | None = None
    period_s: float = 0.006
    duration_s: float | None = None
    latency_every_s: float = 5.0
    latency: LatencyLog = field(default_factory=LatencyLog)
    _now_s: float = field(default=0.0, init=False)
    _next_latency_s: float = field(default=0.0, init=False)

    def start(self) -> None:
        super().start()
        self.clock.expect_start(self.period_s)
        self._next_latency_s = self.latency_every_s

    def read(self, now_s: float) -> SensorFrame:
        self.clock.observe(now_s)
        frame = super().read(now_s)
        self._now_s = now_s
        log_age = self.latency.observe
        for name, joint in frame.joints.items():
            log_age(name, joint.meta, now_s)
        for name, sample in (("load_cell", frame.load_cell), ("insole", frame.insole),
                             ("imu", frame.imu)):
            log_age(name, sample.meta if sample is not None else None, now_s)
        return frame

    def drain_events(self) -> list[ServiceEvent]:
        t = self._now_s
        last = self.duration_s is not None and t + self.period_s >= self.duration_s - 1e-9
        if t >= self._next_latency_s or last:
            self._next_latency_s = t + self.latency_every_s
            return [ServiceEvent("device_latency", self.latency.summary_text()[:192])]
        return []

    def latency_report(self) -> dict[str, dict[str, float]]:
        return self.latency.report()


class EmulatorService:
    """The emulator process as a real-time service of the loop (stepping is a no-op:
    its world follows the wall clock)."""

    name = "emulators"

    def __init__(self, process: Any) -> None:
        self.process = process
        self._stops: list[StopRequest] = []

    def start(self) -> None:
        self.process.start()

    def stop(self) -> None:
        self.process.stop()

    def step(self, t_next_s: float) -> None:
        pass

    def truth(self) -> TruthSample | None:
        truth = self.process.truth()
        if truth is None:
            return None
        return TruthSample(float(truth["t_s"]), truth["q"], truth["qd"], truth["ground"],
                           truth["socket_wrench"], float(truth["cop_x_m"]))

    def drain_events(self) -> list[ServiceEvent]:
        events = []
        for kind, detail in self.process.drain_events():
            if kind == "fall":
                self._stops.append(StopRequest("fall", detail, self.name))
            elif kind not in ("foot_strike", "lift_off"):
                events.append(ServiceEvent(kind, detail))
        return events

    def drain_stop_requests(self) -> list[StopRequest]:
        stops, self._stops = self._stops, []
        return stops


def _context(config: RunConfig, clock: LoopClock, kind: str) -> DeviceContext:
    return DeviceContext(device=config.device, clock=clock,
                         stale_after_s=config.hal.stale_after_s.get(kind, 0.02))


_KIND_KEYS = {"joint": "joints", "load_cell": "load_cell", "insole": "insole", "imu": "imu"}


def _assemble(devices: dict[str, Device], clock: LoopClock, period_s: float,
              plan: FaultPlan | None = None, duration_s: float | None = None) -> ClockedHardwareLayer:
    joints: dict[str, JointActuator] = {}
    slots: dict[str, Device | None] = {"load_cell": None, "insole": None, "imu": None}
    extra: list[Device] = []
    for name, device in devices.items():
        if isinstance(device, JointActuator):
            joint = getattr(getattr(device, "config", None), "joint", name)
            if joint in joints:
                raise HalBuildConfigError(f"hal.devices.{name}: joint '{joint}' is driven twice")
            joints[joint] = device
        elif isinstance(device, LoadCell | Insole | Imu) and slots[device.kind] is None:
            slots[device.kind] = device
        else:
            extra.append(device)
    return ClockedHardwareLayer(joints=joints, load_cell=slots["load_cell"],  # type: ignore[arg-type]
                                insole=slots["insole"], imu=slots["imu"],  # type: ignore[arg-type]
                                extra_devices=extra, clock=clock, plan=plan,
                                period_s=period_s, duration_s=duration_s)


def open_hardware(config: RunConfig, services: ServiceSet) -> HardwareLayer:
    """Mode opener for ``hal.mode: hardware``."""
    return build_hardware_hal(config)


def open_emulated(config: RunConfig, services: ServiceSet) -> HardwareLayer:
    """Mode opener for ``hal.mode: emulated``."""
    hal, emulators = build_emulated_hal(config)
    services.add(EmulatorService(emulators))
    return hal


def build_hardware_hal(config: RunConfig) -> HardwareLayer:
    """Drivers from ``hal.devices`` through the ``prosthesis.devices`` registry."""
    if not config.hal.devices:
        raise HalBuildConfigError("hal.mode 'hardware' needs hal.devices (name -> {type, params})")
    registry = default_registry()
    clock = LoopClock()
    devices: dict[str, Device] = {}
    for name, spec in config.hal.devices.items():
        cls = registry.load(DEVICES, spec.type)
        kind = _KIND_KEYS.get(getattr(cls, "kind", ""), "joints")
        devices[name] = cls.from_config(name, dict(spec.params), _context(config, clock, kind))
    return _assemble(devices, clock, 1.0 / config.scheduler.rate_hz, duration_s=config.duration_s)


# --- emulated ---------------------------------------------------------------------------


def _params(config: RunConfig, name: str, defaults: dict[str, Any],
            transport: dict[str, Any]) -> dict[str, Any]:
    """Defaults, then the config's ``hal.devices.<name>.params``, then the emulated transport."""
    spec = config.hal.devices.get(name)
    merged = {**defaults, **(dict(spec.params) if spec is not None else {})}
    merged.update(transport)
    return merged


def build_emulated_hal(config: RunConfig) -> tuple[HardwareLayer, Any]:
    """Real drivers here; world and emulators in a child process (see
    :mod:`hal.emulators.process`): drives and load cell over SLCAN ptys, IMU
    over a pty, insole over UDP on 127.0.0.1."""
    from hal.drivers.elmo import ElmoDrive
    from hal.drivers.insole_udp import InsoleUdpDriver
    from hal.drivers.sri_loadcell import SriLoadCellDriver
    from hal.drivers.yost_imu import YostImuDriver
    from hal.emulators.process import EmulatorProcess

    try:
        FaultPlanConfig.model_validate(config.hal.faults)
    except ValueError as exc:
        raise HalBuildConfigError(f"hal.faults: {exc}") from exc
    clock = LoopClock()
    ctx = {kind: _context(config, clock, kind) for kind in ("joints", "load_cell", "imu", "insole")}
    insole = InsoleUdpDriver.from_config(
        "insole", _params(config, "insole", {}, {"host": "127.0.0.1", "port": 0}), ctx["insole"])
    insole.bind()  # the sender in the child needs the port; the receiver starts with the HAL
    placeholder = CanBusConfig(interface="slcan", channel="pending")
    cell = SriLoadCellDriver.from_config(
        "load_cell", _params(config, "load_cell", {"layout": "m8123b2", "mode": "poll"},
                             {"can": placeholder.model_dump()}), ctx["load_cell"])
    c = cell.config
    drives = {joint: node for node, joint in enumerate(("knee", "ankle"), start=1)}
    for joint in drives:
        spec = config.hal.devices.get(joint)
        if spec is not None and "node_id" in spec.params:
            drives[joint] = int(spec.params["node_id"])
    layout = {"drives": drives, "insole_port": insole.port, "link": EMULATED_LINK,
              "load_cell": {"layout": c.layout, "request_id": c.request_id, "data_id": c.data_id,
                            "request": c.request, "stream_start": c.stream_start,
                            "stream_stop": c.stream_stop}}
    try:
        emulators = EmulatorProcess(config, layout)
    except Exception:
        insole.stop()
        raise
    devices: dict[str, Device] = {}
    for joint, node_id in drives.items():
        params = _params(config, joint, {"node_id": node_id, "joint": joint, "auto_recover": True},
                         {"can": _slcan(emulators.ports["drives"])})
        devices[joint] = ElmoDrive.from_config(joint, params, ctx["joints"])
    devices["load_cell"] = SriLoadCellDriver.from_config(
        "load_cell", {**c.model_dump(), "can": _slcan(emulators.ports["load_cell"])}, ctx["load_cell"])
    devices["imu"] = YostImuDriver.from_config(
        "imu", _params(config, "imu", {"rate_hz": config.sim.sensors.imu.rate_hz},
                       {"port": emulators.ports["imu"]}), ctx["imu"])
    devices["insole"] = insole
    log.info("emulated HAL: drives on %s, load cell on %s, IMU on %s, insole on udp:%d",
             emulators.ports["drives"], emulators.ports["load_cell"], emulators.ports["imu"], insole.port)
    return _assemble(devices, clock, 1.0 / config.scheduler.rate_hz,
                     duration_s=config.duration_s), emulators


def _slcan(port: str) -> dict[str, Any]:
    # Our chunked SLCAN bus, not python-can's slcan: that one reads a byte per call and
    # drains the port after every frame, so the loop's write waited on the emulator process.
    return CanBusConfig(interface=SLCAN_CHUNKED, channel=port, bitrate=1_000_000).model_dump()
