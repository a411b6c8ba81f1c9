"""A swinging leg with friction, damping and the (damped) joint stops off
conserves energy to the integrator's tolerance (semi-implicit Euler is symplectic: bounded error
O(omega dt), no drift)."""

from __future__ import annotations

import numpy as np

from framework.config.device import DeviceSpec
from framework.config.subject import SubjectSpec
from hal.sim.human import PinnedHuman
from hal.sim.world import SimWorld
from tests.sim.conftest import make_world


def total_energy(world: SimWorld) -> float:
    assert isinstance(world.human, PinnedHuman)
    return world.plant.mechanical_energy() + world.human.spring_energy(world.plant.q)


def swing(device: DeviceSpec, subject: SubjectSpec, plant_rate_hz: float, damping_ratio: float = 0.0,
          friction: bool = False) -> tuple[np.ndarray, SimWorld]:
    world = make_world(device, subject, human={"type": "pinned", "params": {
        "interface": {"damping_ratio": damping_ratio}, "clearance_m": 0.2, "pitch_rad": -0.6, "knee_rad": 0.9,
        "knee_rate_rad_s": 2.0}}, plant={"joint_friction": friction, "stop_stiffness_nm_rad": 0.0,
                                                 "stop_damping_nm_s_rad": 0.0}, plant_rate_hz=plant_rate_hz,
        model_perturbation=0.0)
    energies = [total_energy(world)]
    t = 0.0
    for _ in range(300):  # 2 s at 150 Hz control
        t += 1.0 / 150.0
        world.advance(t)
        energies.append(total_energy(world))
    return np.array(energies), world


def test_energy_conserved_without_dissipation(device: DeviceSpec, subject: SubjectSpec) -> None:
    energies, world = swing(device, subject, 4000.0)
    swing_amplitude = energies.max() - energies.min()
    kinetic_scale = 0.5 * 0.46 * 2.0**2  # initial knee kinetic energy (with rotor inertia), J
    # Tolerance: 0.5 % of the kinetic scale at dt = 0.25 ms over 2 s (measured 0.15 %,
    # first order in dt: 0.6 % at 1 ms, 0.04 % at 62.5 us).
    assert swing_amplitude < 0.005 * kinetic_scale
    assert world.plant.contact.fz == 0.0  # the leg never touched the ground
    assert abs(world.plant.q[3] - 0.9) > 0.05  # and it really swung


def test_energy_error_shrinks_with_the_step(device: DeviceSpec, subject: SubjectSpec) -> None:
    coarse, _ = swing(device, subject, 1000.0)
    fine, _ = swing(device, subject, 4000.0)
    assert np.ptp(fine) < 0.5 * np.ptp(coarse)


def test_joint_friction_dissipates(device: DeviceSpec, subject: SubjectSpec) -> None:
    free, _ = swing(device, subject, 2000.0)
    damped, _ = swing(device, subject, 2000.0, damping_ratio=0.3, friction=True)
    kinetic_scale = 0.5 * 0.46 * 2.0**2
    assert damped[0] - damped[-1] > 0.3 * kinetic_scale  # Coulomb + viscous take most of it
    assert damped[0] - damped[-1] > 20 * abs(free[0] - free[-1])
