"""Device interfaces: small, per kind, the same for simulated, emulated and
real devices. A driver never knows whether it talks to hardware or an emulator.

A driver decodes into a single-slot mailbox; ``latest()`` only returns the
newest sample and never blocks. While the loop runs, drivers receive in the
loop's own thread, as ros2_control's ``read()`` does: :meth:`Device.poll`
drains the transport without blocking and with a bound on the work, so the
loop process has no device receiver threads competing for the GIL (measured:
five of them cost the 1 kHz emulated loop its deadline; docs/decisions/
performance.md, "Emulated HAL, receive in the loop thread"). A driver may use a
thread during start-up (e.g. canopen's SDO client waits for answers) and stops
it in :meth:`Device.enter_loop`. The loop snapshots every device once per tick
through :class:`HardwareLayer.read` and checks ages.
"""

from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Protocol

from framework.services import ServiceEvent
from framework.signals import (
    DeviceHealth,
    FloatArray,
    Health,
    ImuSample,
    InsoleFrame,
    JointCommand,
    JointState,
    SensorFrame,
    Wrench,
    make_device_health,
    make_sensor_frame,
)


class Device(ABC):
    """Common surface of every device."""

    kind: str = "device"

    def __init__(self, name: str) -> None:
        self.name = name

    @abstractmethod
    def start(self) -> None:
        """Open transports, configure the device, start receiving. Idempotent."""

    @abstractmethod
    def stop(self) -> None:
        """Stop streaming and close transports. Idempotent, never raises."""

    @abstractmethod
    def health(self, now_s: float) -> DeviceHealth:
        """Rate, age of the last sample, loss and error counters."""

    def poll(self, now_s: float) -> None:  # noqa: B027 - optional hook
        """Called once per tick before ``latest()``, in the loop's thread: receive what
        has arrived (non-blocking, bounded per call) and send per-tick requests (e.g.
        a load-cell sample)."""

    def enter_loop(self) -> None:  # noqa: B027 - optional hook
        """The loop is about to run (after every device has started and the drives are
        enabled): stop any start-up receiver thread; from now on :meth:`poll` receives.
        Idempotent."""


class JointActuator(Device):
    kind = "joint"

    @abstractmethod
    def latest(self) -> JointState | None: ...

    @abstractmethod
    def command_torque(self, torque_nm: float, now_s: float) -> None:
        """Output-side torque for the next period."""

    @abstractmethod
    def enable(self) -> None: ...

    @abstractmethod
    def disable(self) -> None:
        """Zero torque and disable the power stage."""


class LoadCell(Device):
    kind = "load_cell"

    @abstractmethod
    def latest(self) -> Wrench | None: ...

    def zero(self) -> None:
        """Take the current reading as the offset."""


class Insole(Device):
    kind = "insole"

    @abstractmethod
    def latest(self) -> InsoleFrame | None: ...


class Imu(Device):
    kind = "imu"

    @abstractmethod
    def latest(self) -> ImuSample | None: ...


@dataclass
class HardwareLayer:
    """The set of devices of one run, behind one read/write surface. Devices only:
    whatever runs beside them (the simulated world, an emulator process) is a
    :class:`framework.services.Service` that the mode opener adds to the run's
    services, and the loop steps it."""

    joints: dict[str, JointActuator]
    load_cell: LoadCell | None = None
    insole: Insole | None = None
    imu: Imu | None = None
    extra_devices: list[Device] = field(default_factory=list)
    _drives_enabled: bool = field(default=True, init=False, repr=False)
    #: the tick record buffer's values (framework.telemetry.pack.RecordBuffer) while bound
    _record: list[Any] | None = field(default=None, init=False, repr=False)

    def devices(self) -> list[Device]:
        # called once per tick by read(): no comprehension (a function frame in 3.11), no copies
        found: list[Device] = list(self.joints.values())
        if self.load_cell is not None:
            found.append(self.load_cell)
        if self.insole is not None:
            found.append(self.insole)
        if self.imu is not None:
            found.append(self.imu)
        if self.extra_devices:
            found += self.extra_devices
        return found

    def start(self) -> None:
        for device in self.devices():
            device.start()
        for joint in self.joints.values():
            joint.enable()
        self._drives_enabled = True
        for device in self.devices():  # from here every device receives in read()
            device.enter_loop()

    def stop(self) -> None:
        for joint in self.joints.values():
            with contextlib.suppress(Exception):  # stopping must reach every device
                joint.disable()
        for device in self.devices():
            with contextlib.suppress(Exception):
                device.stop()

    def bind_record(self, values: list[Any] | None) -> bool:
        """Opt in to the tick record buffer (docs/architecture.md, "The tick record
        buffer"): from now on :meth:`read` stores the frame's joint samples, the first
        joint's sample meta and the device healths into ``values`` at the record's indices
        as it makes the frame. Only a joints-only layer takes it (a load cell, insole or IMU
        is packed by the loop as before): returns whether it is bound. ``None`` unbinds."""
        # a subclass that reads its own way (hal/build.py's clocked layer) does not store: not bound
        bound = (values is not None and type(self).read is HardwareLayer.read and self.load_cell is None
                 and self.insole is None and self.imu is None)
        self._record = values if bound else None
        return bound

    def read(self, now_s: float) -> SensorFrame:
        devices = self.devices()  # once per tick: polled and health-checked in the same order
        for device in devices:
            device.poll(now_s)
        joints = {}
        for name, joint in self.joints.items():
            sample = joint.latest()
            if sample is not None:
                joints[name] = sample
        load_cell, insole, imu = self.load_cell, self.insole, self.imu
        frame = make_sensor_frame(  # the maker: the same frozen frame without the class call
            t_s=now_s,
            joints=joints,
            load_cell=load_cell.latest() if load_cell is not None else None,
            insole=insole.latest() if insole is not None else None,
            imu=imu.latest() if imu is not None else None,
            devices=tuple([device.health(now_s) for device in devices]),
        )
        record = self._record
        if record is not None and frame.load_cell is None and frame.insole is None and frame.imu is None:
            _store_frame(record, frame)
        return frame

    def write(self, command: JointCommand) -> None:
        """Torques to the drives. ``enabled=False`` (drives lost, from the safety layer)
        disables the power stages on its falling edge and re-enables them when it returns."""
        if command.enabled != self._drives_enabled:
            for joint in self.joints.values():
                with contextlib.suppress(Exception):  # every drive must get the transition
                    joint.enable() if command.enabled else joint.disable()
            self._drives_enabled = command.enabled
        for name, joint in self.joints.items():
            joint.command_torque(command.torque_nm.get(name, 0.0) if command.enabled else 0.0, command.t_s)

    def drain_events(self) -> list[ServiceEvent]:
        """Events of the device layer since the last call (e.g. latency reports)."""
        return []

    def latency_report(self) -> dict[str, dict[str, float]]:
        """Per device, sample -> snapshot latency where the layer measures it (ms)."""
        return {}


def _store_frame(record: list[Any], frame: SensorFrame) -> None:
    """The joints-only frame's record values, as ``framework.telemetry.pack`` packs them
    (the same values, the same choices; indices ``R_*`` of that module, checked there at
    import against the record's dtype)."""
    joints = frame.joints
    knee = joints.get("knee")
    if knee is not None:
        record[17], record[19], record[21] = knee.position_rad, knee.velocity_rad_s, knee.torque_nm
    ankle = joints.get("ankle")
    if ankle is not None:
        record[18], record[20], record[22] = ankle.position_rad, ankle.velocity_rad_s, ankle.torque_nm
    if joints:  # the first joint's meta stands for the joints input
        meta = next(iter(joints.values())).meta
        record[62], record[66], record[70] = meta.seq, meta.t_sample_s, meta.health
    i = 80  # device slot k: health at 80 + k, age at 88 + k, lost at 96 + k; eight slots
    for device in frame.devices:
        if i == 88:
            break
        record[i], record[i + 8], record[i + 16] = device.health, device.age_s * 1e3, device.lost
        i += 1


def ok_health(name: str, rate_hz: float, age_s: float, received: int, lost: int = 0,
              errors: int = 0, stale_after_s: float = 0.05) -> DeviceHealth:
    """Health from counters, marking the device stale when its sample is too old."""
    health = Health.OK if age_s <= stale_after_s else Health.STALE
    reason = "" if health is Health.OK else f"last sample {age_s * 1e3:.1f} ms old"
    return make_device_health(name, health, rate_hz, age_s, received, lost, errors, reason)  # signals._maker


class WorldSensors(Protocol):
    """What the simulated world offers the devices that read it.

    Implemented by ``hal.sim`` (the plant plus sensor models). The in-process
    simulated devices and the wire-level emulators both read through it, so
    the sensor models (noise, rates, delays) exist once. Times are on the
    world's clock (seconds). Readings returned are what the sensor reports,
    never the truth.
    """

    def now_s(self) -> float: ...

    def joint_reading(self, name: str) -> tuple[float, float, float, float]:
        """(t_sample_s, position_rad, velocity_rad_s, torque_nm) of the encoder / drive."""
        ...

    def set_joint_torque(self, name: str, torque_nm: float) -> None:
        """Torque command the drive applies from now on (output side)."""
        ...

    def load_cell_reading(self) -> tuple[float, FloatArray]:
        """(t_sample_s, [fx, fy, fz, mx, my, mz]) in the sensor frame."""
        ...

    def insole_reading(self) -> tuple[int, float, FloatArray]:
        """(scan number, t_sample_s, cell pressures kPa) of the newest scan delivered."""
        ...

    def imu_reading(self) -> tuple[int, float, FloatArray, FloatArray, FloatArray]:
        """(sample number, t_sample_s, quat wxyz, gyro rad/s, accel m/s^2)."""
        ...
