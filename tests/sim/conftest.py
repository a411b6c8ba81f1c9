"""Shared fixtures of the simulated-world tests: real device, subject and terrain files."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from framework.config.device import DeviceSpec
from framework.config.loader import load_data_file
from framework.config.sim import SimConfig
from framework.config.subject import SubjectSpec
from hal.sim.world import SimWorld

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


@pytest.fixture(scope="session")
def device() -> DeviceSpec:
    return load_data_file("devices", "ampro3", DeviceSpec, CONFIGS)


@pytest.fixture(scope="session")
def subject() -> SubjectSpec:
    return load_data_file("subjects", "subject1", SubjectSpec, CONFIGS)


def make_world(device: DeviceSpec, subject: SubjectSpec, **sim: Any) -> SimWorld:
    return SimWorld(device, subject, SimConfig.model_validate(sim), CONFIGS)


def hold_joints(world: SimWorld, kp: float = 300.0, kd: float = 10.0) -> None:
    """A joint-space PD on the encoder readings, through the world's sensor surface."""
    for name in ("knee", "ankle"):
        _, position, velocity, _ = world.joint_reading(name)
        world.set_joint_torque(name, -kp * position - kd * velocity)
