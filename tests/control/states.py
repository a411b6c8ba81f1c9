"""Synthetic but consistent subsystem states for controller tests."""

from __future__ import annotations

import numpy as np

from framework.gait import Gait
from framework.model import DeviceModel
from framework.signals import Domain, EstimatedState


def stance_state(model: DeviceModel, gait: Gait, tau: float, rng: np.random.Generator,
                 noise: float = 0.05) -> EstimatedState:
    """Foot-flat stance state near the desired trajectory at phase ``tau``."""
    k = gait.curve(Domain.STANCE, "knee").value(tau) + rng.normal(0, noise)
    a = gait.curve(Domain.STANCE, "ankle").value(tau) + rng.normal(0, noise)
    kd, ad = rng.normal(0, 1.5), rng.normal(0, 1.0)
    q = np.array([0.0, 0.0, a - k, k, a])
    model.forward_kinematics(q)
    sx, sz, _ = model.pose("sole")
    q[0], q[1] = -sx, -sz  # sole at the world origin
    model.compute(q, np.zeros(5))
    j = model.J_h
    rate = ad - kd
    v = -(j[0:2, 2] * rate + j[0:2, 3] * kd + j[0:2, 4] * ad)
    qd = np.array([v[0], v[1], rate, kd, ad])
    socket = np.array([rng.normal(30, 20), -rng.uniform(300, 700), rng.normal(0, 10)])
    ground = np.array([np.nan, rng.uniform(300, 700), rng.normal(0, 30)])
    return EstimatedState(0.0, q, qd, Domain.STANCE, tau, socket, ground, True)


def swing_state(gait: Gait, tau: float, rng: np.random.Generator, noise: float = 0.05) -> EstimatedState:
    k = gait.curve(Domain.NON_STANCE, "knee").value(tau) + rng.normal(0, noise)
    a = gait.curve(Domain.NON_STANCE, "ankle").value(tau) + rng.normal(0, noise)
    q = np.array([0.3, 0.9, rng.uniform(-0.4, 0.3), k, a])
    qd = np.array([0.8, rng.normal(0, 0.2), rng.normal(0, 2), rng.normal(0, 4), rng.normal(0, 2)])
    socket = np.array([rng.normal(0, 20), rng.normal(-60, 20), rng.normal(0, 3)])
    ground = np.array([np.nan, 0.0, 0.0])
    return EstimatedState(0.0, q, qd, Domain.NON_STANCE, tau, socket, ground, False)
