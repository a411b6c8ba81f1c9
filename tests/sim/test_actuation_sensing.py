"""Gear losses that grow with the load, and a load cell delivered with the CAN poll's latency
(issue 12 item 4)."""

from __future__ import annotations

import math

import pytest

from framework.config.device import DeviceSpec
from framework.config.subject import SubjectSpec
from tests.sim.conftest import make_world


def test_gear_friction_grows_with_the_transmitted_torque(device: DeviceSpec, subject: SubjectSpec) -> None:
    world = make_world(device, subject, model_perturbation=0.0, human={"type": "pinned"})
    plant = world.plant
    spec = device.joints.knee
    vs = plant.config.coulomb_velocity_scale_rad_s
    for command in (0.0, 20.0, 80.0):
        applied, torque, _ = plant._drive(command, 0.3, 1.0, 1e-3, plant._knee)
        coulomb = spec.coulomb_friction_nm + (1.0 - spec.efficiency) * command
        assert applied == command
        assert torque == pytest.approx(-(spec.viscous_friction_nm_s_rad + coulomb * math.tanh(1.0 / vs)))
    # the limit is the motor's peak through the gear; at it, (1 - eta) of it is lost while moving
    applied, torque, _ = plant._drive(1e4, 0.3, 1.0, 1e-3, plant._knee)
    assert applied == pytest.approx(spec.motor_peak_torque_nm * spec.gear_ratio)
    assert applied + torque == pytest.approx(spec.torque_limit_nm - spec.coulomb_friction_nm
                                             - spec.viscous_friction_nm_s_rad, rel=1e-3)
    off = make_world(device, subject, model_perturbation=0.0, human={"type": "pinned"},
                     plant={"load_dependent_friction": False})
    applied, torque, _ = off.plant._drive(1e4, 0.3, 1.0, 1e-3, off.plant._knee)
    assert applied == pytest.approx(spec.torque_limit_nm)


def test_load_cell_sample_is_one_poll_old(device: DeviceSpec, subject: SubjectSpec) -> None:
    world = make_world(device, subject, sensors={"load_cell": {"delay_s": 0.006}})
    for k in range(1, 20):
        world.advance(k / 166.0)
    t_sample, _ = world.load_cell_reading()
    assert world.t - t_sample == pytest.approx(0.006, abs=0.5 / world.sim.plant_rate_hz)
