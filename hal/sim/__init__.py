"""The simulated world (``hal.mode: sim``): plant, terrain, human, sensor
models and the simulated devices. :func:`build_sim_hal` is what the loop calls."""

from __future__ import annotations

from typing import TYPE_CHECKING

from hal.interfaces import HardwareLayer, JointActuator

if TYPE_CHECKING:
    from framework.config.models import RunConfig

__all__ = ["build_sim_hal"]


def build_sim_hal(config: RunConfig) -> HardwareLayer:
    """Devices behind the standard interfaces, in lockstep with a fresh
    :class:`hal.sim.world.SimWorld` (``HardwareLayer.world``)."""
    from framework.insole import insole_layout
    from hal.sim.devices import SimImu, SimInsole, SimJoint, SimLoadCell
    from hal.sim.world import SimWorld

    world = SimWorld.from_config(config)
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
        world=world,
    )
