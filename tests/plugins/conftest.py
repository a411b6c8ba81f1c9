"""Fixtures the controller-plugin tests share: the AMPRO3 device file and the normative gait."""

from __future__ import annotations

import pytest

from framework.config.device import DeviceSpec
from framework.config.loader import load_data_file
from framework.gait import Gait, load_gait
from tests.conftest import REPO
from tests.control.knee_qp import GAIT


@pytest.fixture(scope="module")
def device() -> DeviceSpec:
    return load_data_file("devices", "ampro3", DeviceSpec, REPO / "configs")


@pytest.fixture(scope="module")
def gait() -> Gait:
    return load_gait(GAIT)
