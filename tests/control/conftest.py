"""Shared fixtures: the AMPRO3 device file and its model."""

from __future__ import annotations

from pathlib import Path

import pytest

from framework.config.device import DeviceSpec
from framework.config.loader import load_data_file
from framework.model import DeviceModel

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def device() -> DeviceSpec:
    return load_data_file("devices", "ampro3", DeviceSpec, ROOT / "configs")


@pytest.fixture()
def model(device: DeviceSpec) -> DeviceModel:
    return DeviceModel(device)
