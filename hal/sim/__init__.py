"""The simulated world (``hal.mode: sim``): plant, terrain, human, sensor
models and the simulated devices.

:func:`open_sim` is the mode opener (entry point ``sim`` in
``prosthesis.hal_modes``): it builds one :class:`~hal.sim.world.SimWorld`, the
devices that read it, and adds the world to the run's services as a lockstep
:class:`SimWorldService` - the loop steps it one control period per tick and
never learns that a simulator runs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from framework.services import ServiceBase, TruthSample
from hal.interfaces import HardwareLayer, JointActuator

if TYPE_CHECKING:
    from framework.config.models import RunConfig
    from framework.services import ServiceSet
    from hal.sim.world import SimWorld

__all__ = ["SimWorldService", "build_sim_devices", "open_sim"]

#: World events that are the world's own bookkeeping, not record events.
_QUIET = frozenset({"foot_strike", "lift_off"})


class SimWorldService(ServiceBase):
    """A :class:`SimWorld` as a lockstep service of the loop."""

    name = "sim"

    def __init__(self, world: SimWorld) -> None:
        super().__init__()
        self.world = world

    def start(self) -> None:
        self.world.start()

    def stop(self) -> None:
        self.world.stop()

    def step(self, t_next_s: float) -> None:
        self.world.advance(t_next_s)
        for kind, detail in self.world.drain_events():
            if kind == "fall":
                self.request_stop("fall", detail)
            elif kind not in _QUIET:
                self.emit(kind, detail)

    def truth(self) -> TruthSample:
        truth = self.world.truth()
        return TruthSample(float(truth["t_s"]), truth["q"], truth["qd"], truth["ground"],
                           truth["socket_wrench"], float(truth["cop_x_m"]))


def build_sim_devices(config: RunConfig, world: SimWorld) -> HardwareLayer:
    """The simulated devices behind the standard interfaces, reading ``world``."""
    from framework.insole import insole_layout
    from hal.sim.devices import SimImu, SimInsole, SimJoint, SimLoadCell

    stale = config.hal.stale_after_s
    rate = config.scheduler.rate_hz
    sensors = config.sim.sensors
    joints: dict[str, JointActuator] = {
        name: SimJoint(name, world, rate, stale.get("joints", 0.02)) for name in ("knee", "ankle")
    }
    device = config.device
    insole = SimInsole(world, insole_layout(device.foot.insole), device.foot.insole.full_scale_kpa,
                       sensors.insole.scan_rate_hz, sensors.insole.delay_s, stale.get("insole", 0.015))
    return HardwareLayer(
        joints=joints,
        load_cell=SimLoadCell(world, rate, stale.get("load_cell", 0.02)),
        insole=insole,
        imu=SimImu(world, sensors.imu.rate_hz, sensors.imu.delay_s, stale.get("imu", 0.02)),
    )


def open_sim(config: RunConfig, services: ServiceSet) -> HardwareLayer:
    """Mode opener for ``hal.mode: sim``."""
    from hal.errors import HalConfigError
    from hal.sim.human import HumanConfigError
    from hal.sim.world import SimWorld

    try:
        world = SimWorld.from_config(config)
    except HumanConfigError as exc:
        raise HalConfigError(str(exc)) from exc
    services.add(SimWorldService(world))
    return build_sim_devices(config, world)
