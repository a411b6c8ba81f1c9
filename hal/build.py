"""HAL assembly for ``hal.mode: emulated`` and ``hal.mode: hardware``.

``emulated``: the real drivers over real transports (python-can ``virtual``
bus for the drives and, on a second channel, the load cell; a pseudo-terminal
for the IMU; UDP on 127.0.0.1 for the insole), talking to emulators driven by
the simulated world, which a thread advances in real time. The HAL's
``world`` is a :class:`hal.emulators.world.RealTimeWorld` without
``advance``, so the loop's ``HardwareLayer.advance`` is a no-op.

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

from framework.config.models import RunConfig
from framework.registry import DEVICES, default_registry
from framework.signals import SensorFrame
from hal.drivers.base import DeviceContext
from hal.faults import FaultPlan, FaultPlanConfig
from hal.interfaces import Device, HardwareLayer, Imu, Insole, JointActuator, LoadCell
from hal.transports.can_bus import CanBusConfig

log = logging.getLogger(__name__)


class HalBuildConfigError(ValueError):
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


@dataclass
class ClockedHardwareLayer(HardwareLayer):
    """A HardwareLayer whose drivers stamp samples on :attr:`clock`."""

    clock: LoopClock = field(default_factory=LoopClock)
    plan: FaultPlan | None = None
    period_s: float = 0.006

    def start(self) -> None:
        super().start()
        self.clock.expect_start(self.period_s)

    def read(self, now_s: float) -> SensorFrame:
        self.clock.observe(now_s)
        return super().read(now_s)


def _context(config: RunConfig, clock: LoopClock, kind: str) -> DeviceContext:
    return DeviceContext(device=config.device, clock=clock,
                         stale_after_s=config.hal.stale_after_s.get(kind, 0.02))


_KIND_KEYS = {"joint": "joints", "load_cell": "load_cell", "insole": "insole", "imu": "imu"}


def _assemble(devices: dict[str, Device], clock: LoopClock, period_s: float, world: Any = None,
              plan: FaultPlan | None = None) -> ClockedHardwareLayer:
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
                                world=world, extra_devices=extra, clock=clock, plan=plan,
                                period_s=period_s)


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
    return _assemble(devices, clock, 1.0 / config.scheduler.rate_hz)


# --- emulated ---------------------------------------------------------------------------


def _params(config: RunConfig, name: str, defaults: dict[str, Any],
            transport: dict[str, Any]) -> dict[str, Any]:
    """Defaults, then the config's ``hal.devices.<name>.params``, then the emulated transport."""
    spec = config.hal.devices.get(name)
    merged = {**defaults, **(dict(spec.params) if spec is not None else {})}
    merged.update(transport)
    return merged


def build_emulated_hal(config: RunConfig) -> HardwareLayer:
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
    insole.start()  # bind now: the sender in the child needs the port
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
    layout = {"drives": drives, "insole_port": insole.port,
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
    return _assemble(devices, clock, 1.0 / config.scheduler.rate_hz, world=emulators)


def _slcan(port: str) -> dict[str, Any]:
    # 0 s after open: a pty needs no adapter boot time (python-can waits 2 s by default)
    return CanBusConfig(interface="slcan", channel=port, bitrate=1_000_000,
                        options={"sleep_after_open": 0.0}).model_dump()
