"""HAL modes ``emulated`` and ``hardware``: the openers registered in the
``prosthesis.hal_modes`` entry-point group (``hal.open`` resolves them).

``hardware`` (:func:`open_hardware`): each entry of ``hal.devices`` (name ->
{type, params}) is loaded from the ``prosthesis.devices`` registry and built
with ``cls.from_config(name, params, context)``.

``emulated`` (:func:`open_emulated`): hardware mode with generated device
specs. The same registered drivers over real transports talk to emulators that
the simulated world drives in a child process (:mod:`hal.emulators.process`):
drives and load cell over SLCAN (a Unix-domain socket by default, see
``EMULATED_CAN_LINK``), the Yost stream over a serial link (TCP on 127.0.0.1 by
default, see ``EMULATED_LINK``), the insole over UDP on 127.0.0.1. The child is the run's ``emulators`` service (added to the
:class:`~framework.services.ServiceSet`); its layout is the typed
:class:`~hal.emulators.layout.EmulatorLayout`.

Both stamp samples on the loop's clock (:class:`LoopClock`), which
:class:`ClockedHardwareLayer` aligns with the scheduler's ``t`` on every read.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from framework.config.base import PluginSpec
from framework.config.models import RunConfig
from framework.registry import DEVICES, PluginError, Registry, default_registry
from framework.services import ServiceEvent, ServiceSet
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
#: How the emulated SLCAN adapters reach the drivers: "unix" (a Unix-domain stream socket),
#: "tcp" or "pty". The loop writes to the drives' and the load cell's adapters every tick; a
#: write over TCP loopback cost ~18 us, over a Unix socket ~9 us (same run; both delivered in
#: the writer's system call, no workqueue). The Yost link stays EMULATED_LINK (pyserial).
EMULATED_CAN_LINK = "unix"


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

    It also logs each device's latency (sample -> the loop's snapshot):
    :meth:`latency_report`, and a ``device_latency`` event from
    :meth:`drain_events` every ``latency_every_s`` of loop time and on the last
    tick of a run with a duration (the run summary's ``devices`` entries come
    from ``health()``, which has no latency field).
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
        """Device-layer events since the last call: the periodic latency report."""
        t = self._now_s
        last = self.duration_s is not None and t + self.period_s >= self.duration_s - 1e-9
        if t >= self._next_latency_s or last:
            self._next_latency_s = t + self.latency_every_s
            return [ServiceEvent("device_latency", self.latency.summary_text()[:192])]
        return []

    def latency_report(self) -> dict[str, dict[str, float]]:
        """Per device: samples seen, p50 / p99 / max sample-to-snapshot latency in ms."""
        return self.latency.report()


def _context(config: RunConfig, clock: LoopClock, kind: str) -> DeviceContext:
    return DeviceContext(device=config.device, clock=clock,
                         stale_after_s=config.hal.stale_after_s.get(kind, 0.02))


_KIND_KEYS = {"joint": "joints", "load_cell": "load_cell", "insole": "insole", "imu": "imu"}


def _device_class(registry: Registry, name: str, spec: PluginSpec) -> Any:
    try:
        return registry.load(DEVICES, spec.type)
    except PluginError as exc:
        raise HalConfigError(f"hal.devices.{name}: {exc}") from exc


def _build_device(registry: Registry, config: RunConfig, clock: LoopClock, name: str,
                  spec: PluginSpec) -> Device:
    cls = _device_class(registry, name, spec)
    kind = _KIND_KEYS.get(getattr(cls, "kind", ""), "joints")
    device: Device = cls.from_config(name, dict(spec.params), _context(config, clock, kind))
    return device


def _assemble(devices: dict[str, Device], clock: LoopClock, period_s: float,
              duration_s: float | None = None) -> ClockedHardwareLayer:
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
                                extra_devices=extra, clock=clock, period_s=period_s,
                                duration_s=duration_s)


def _open_devices(config: RunConfig, specs: dict[str, PluginSpec], clock: LoopClock,
                  registry: Registry, built: dict[str, Device] | None = None) -> ClockedHardwareLayer:
    devices: dict[str, Device] = dict(built or {})
    try:
        for name, spec in specs.items():
            if name not in devices:
                devices[name] = _build_device(registry, config, clock, name, spec)
        return _assemble(devices, clock, 1.0 / config.scheduler.rate_hz, config.duration_s)
    except BaseException:
        for device in devices.values():
            device.stop()  # e.g. the insole's socket, bound before the child started
        raise


def open_hardware(config: RunConfig, services: ServiceSet) -> HardwareLayer:
    """``hal.mode: hardware``: drivers from ``hal.devices`` through the ``prosthesis.devices``
    registry (no services)."""
    if not config.hal.devices:
        raise HalBuildConfigError("hal.mode 'hardware' needs hal.devices (name -> {type, params})")
    return _open_devices(config, dict(config.hal.devices), LoopClock(), default_registry())


# --- emulated ---------------------------------------------------------------------------

#: (device name, registered type, default params) of the emulated rig; the config's
#: ``hal.devices.<name>.params`` override the defaults, the emulated transports override both.
EMULATED_DEVICES: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("knee", "elmo_canopen", {"node_id": 1, "joint": "knee", "auto_recover": True}),
    ("ankle", "elmo_canopen", {"node_id": 2, "joint": "ankle", "auto_recover": True}),
    ("load_cell", "sri_loadcell_can", {"layout": "m8123b2", "mode": "poll"}),
    ("imu", "yost_imu_serial", {}),
    ("insole", "insole_udp", {}),
)


def emulated_device_specs(config: RunConfig, ports: Any = None, insole_port: int = 0) -> dict[str, PluginSpec]:
    """The device specs of the emulated rig; ``ports`` (:class:`EmulatorPorts`) fills in the
    transports (placeholders until the child has reported them)."""
    transport: dict[str, dict[str, Any]] = {
        "knee": {"can": _slcan(ports.drives if ports else "pending")},
        "ankle": {"can": _slcan(ports.drives if ports else "pending")},
        "load_cell": {"can": _slcan(ports.load_cell if ports else "pending")},
        "imu": {"port": ports.imu if ports else "pending"},
        "insole": {"host": "127.0.0.1", "port": insole_port},
    }
    specs: dict[str, PluginSpec] = {}
    for name, type_, defaults in EMULATED_DEVICES:
        user = config.hal.devices.get(name)
        if user is not None and user.type != type_:
            raise HalBuildConfigError(f"hal.devices.{name}: emulated mode emulates a '{type_}', "
                                      f"not '{user.type}'")
        params = dict(defaults)
        if name == "imu":
            params["rate_hz"] = config.sim.sensors.imu.rate_hz
        params.update(dict(user.params) if user is not None else {})
        params.update(transport[name])
        specs[name] = PluginSpec(type=type_, params=params)
    return specs


def open_emulated(config: RunConfig, services: ServiceSet) -> HardwareLayer:
    """``hal.mode: emulated``: the hardware drivers against emulators in a child process,
    which becomes the ``emulators`` service."""
    from hal.emulators.layout import EmulatorLayout, LoadCellLayout
    from hal.emulators.process import EmulatorProcess

    try:
        FaultPlanConfig.model_validate(config.hal.faults)
    except ValueError as exc:
        raise HalBuildConfigError(f"hal.faults: {exc}") from exc
    registry = default_registry()
    clock = LoopClock()
    specs = emulated_device_specs(config)
    # The insole binds first: the sender in the child needs its port (its receiver thread
    # starts with the HAL).
    insole = _build_device(registry, config, clock, "insole", specs["insole"])
    bind = getattr(insole, "bind", None)
    insole_port = int(bind()) if callable(bind) else int(specs["insole"].params.get("port", 0))
    try:
        cell_cls = _device_class(registry, "load_cell", specs["load_cell"])
        c = cell_cls.parse_config("load_cell", dict(specs["load_cell"].params))
        drives = {name: int(specs[name].params["node_id"]) for name in ("knee", "ankle")}
        layout = EmulatorLayout(
            drives=drives, insole_port=insole_port, link=EMULATED_LINK, can_link=EMULATED_CAN_LINK,
            load_cell=LoadCellLayout(layout=c.layout, request_id=c.request_id, data_id=c.data_id,
                                     request=c.request, stream_start=c.stream_start,
                                     stream_stop=c.stream_stop),
            # the emulated insole computer signs with the key the driver was configured with
            insole_hmac_key_file=specs["insole"].params.get("hmac_key_file"),
            insole_hmac_key_env=specs["insole"].params.get("hmac_key_env"))
        emulators = EmulatorProcess(config, layout)
    except BaseException:
        insole.stop()
        raise
    try:
        hal = _open_devices(config, emulated_device_specs(config, emulators.ports, insole_port),
                            clock, registry, built={"insole": insole})
    except BaseException:
        emulators.stop()
        raise
    services.add(emulators)
    log.info("emulated HAL: drives on %s, load cell on %s, IMU on %s, insole on udp:%d",
             emulators.ports.drives, emulators.ports.load_cell, emulators.ports.imu, insole_port)
    return hal


def _slcan(port: str) -> dict[str, Any]:
    # Our chunked SLCAN bus, not python-can's slcan: that one reads a byte per call and
    # drains the port after every frame, so the loop's write waited on the emulator process.
    return CanBusConfig(interface=SLCAN_CHUNKED, channel=port, bitrate=1_000_000).model_dump()
