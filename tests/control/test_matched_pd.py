"""The PD matched to the ID-CLF-QPs' output dynamics (issue 12 item 1)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from framework.clf import ResClf
from framework.config.device import DeviceSpec
from framework.config.loader import load_data_file
from framework.config.subject import SubjectSpec
from framework.controller import ControllerContext
from framework.gait import load_gait
from framework.model import KNEE_INDEX, DeviceModel
from framework.signals import Domain
from plugins.trajectory_pd import TrajectoryPD, effective_knee_inertia, matched_gains

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
GAIT = CONFIGS / "gaits" / "normative.yaml"


@pytest.fixture(scope="module")
def device() -> DeviceSpec:
    return load_data_file("devices", "ampro3", DeviceSpec, CONFIGS)


def test_effective_inertia_is_the_reflected_rotor_plus_the_leg_under_each_constraint(device: DeviceSpec) -> None:
    gait = load_gait(GAIT)
    rotor = device.joints.knee.reflected_inertia_kgm2
    stance = effective_knee_inertia(device, gait, Domain.STANCE)
    swing = effective_knee_inertia(device, gait, Domain.NON_STANCE)
    # armature-dominated (issue 12: 0.176 kg m^2), more than the rotor alone, less than the
    # rotor plus the shank and foot about a fixed knee
    model = DeviceModel(device, include_armature=True)
    model.compute(np.array([0.0, 0.0, 0.0, 0.3, 0.0]), np.zeros(5))
    assert rotor < stance < model.D[KNEE_INDEX, KNEE_INDEX] + 0.05
    assert rotor < swing < model.D[KNEE_INDEX, KNEE_INDEX]
    assert stance == pytest.approx(0.176, abs=0.01) and swing == pytest.approx(0.176, abs=0.01)


@pytest.mark.parametrize("eps", [0.1, 0.05, 0.034, 0.025])
def test_matched_gains_are_inertia_times_the_care_gains(device: DeviceSpec, eps: float) -> None:
    gait = load_gait(GAIT)
    kp, kd = ResClf.build(np.eye(2), eps).pd_gains()
    gains = matched_gains(device, gait, eps)
    for domain, (p, d) in gains.items():
        inertia = effective_knee_inertia(device, gait, domain)
        assert p == pytest.approx(inertia * kp[0, 0]) and d == pytest.approx(inertia * kd[0, 0])
    # 0.1 -> 17.7 N m/rad (8.5x softer than the tuned 150), 0.034 -> ~153
    assert gains[Domain.STANCE][0] == pytest.approx({0.1: 17.7, 0.05: 70.7, 0.034: 152.9, 0.025: 282.8}[eps], rel=0.01)


def test_pd_takes_matched_gains_only_when_asked(device: DeviceSpec) -> None:
    subject = load_data_file("subjects", "subject1", SubjectSpec, CONFIGS)
    context = ControllerContext("knee", 166.0, device, subject, str(GAIT))
    tuned = TrajectoryPD.from_params({}, "knee")
    matched = TrajectoryPD.from_params({"gain_source": "epsilon", "epsilon": 0.05}, "knee")
    assert isinstance(tuned, TrajectoryPD) and isinstance(matched, TrajectoryPD)
    tuned.configure(context)
    matched.configure(context)
    assert tuned.gains(Domain.STANCE) == (150.0, 5.0) and tuned.gains(Domain.NON_STANCE) == (60.0, 2.0)
    assert matched.gains(Domain.STANCE)[0] == pytest.approx(70.7, rel=0.01)
    assert TrajectoryPD.uses_epsilon({"gain_source": "epsilon"}) and not TrajectoryPD.uses_epsilon({})
    ankle = TrajectoryPD.from_params({"gain_source": "epsilon", "joint": "ankle"}, "ankle")
    with pytest.raises(ValueError, match="knee only"):
        ankle.configure(context)
