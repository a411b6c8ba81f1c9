"""Stand-in device set (``hal.mode: standin``): the prosthesis on a bench
stand with the socket clamped and the foot free, joints only.

Each joint is a damped pendulum (link mass and COM from the device file,
reflected rotor inertia, viscous friction); no load cell, insole or IMU. It is
cheap enough for loop-timing benchmarks at several kHz and for developing a
controller plugin without the full simulated world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from framework.config.device import DeviceSpec, JointSpec
from framework.services import ServiceBase, ServiceSet
from framework.signals import (
    DeviceHealth,
    Health,
    JointState,
    make_device_health,
    make_joint_state,
    make_sample_meta,
)
from hal.interfaces import HardwareLayer, JointActuator

if TYPE_CHECKING:
    from framework.config.models import RunConfig

GRAVITY = 9.81
_OK = Health.OK


@dataclass
class _Pendulum:
    inertia: float
    gravity_moment: float  # m g l_com about the axis
    viscous: float
    q: float = 0.0
    qd: float = 0.0
    torque: float = 0.0

    def step(self, dt: float) -> None:
        qdd = (self.torque - self.viscous * self.qd - self.gravity_moment * math.sin(self.q)) / self.inertia
        self.qd += qdd * dt
        self.q += self.qd * dt


class BenchStand:
    """The stand's world: integrates the two joints at a fixed sub-step."""

    def __init__(self, device: DeviceSpec, substep_s: float = 0.0005) -> None:
        links = device.links
        shank_foot = links.shank.mass_kg + links.foot.mass_kg
        com_shank = abs(links.shank.com_m[1])
        knee_com = (links.shank.mass_kg * com_shank + links.foot.mass_kg * links.shank.length_m) / shank_foot
        self.joints = {
            "knee": self._pendulum(device.joints.knee, links.shank.inertia_kgm2 + links.shank.mass_kg * com_shank**2
                                   + links.foot.mass_kg * links.shank.length_m**2, shank_foot * GRAVITY * knee_com),
            "ankle": self._pendulum(device.joints.ankle, links.foot.inertia_kgm2 + links.foot.mass_kg
                                    * math.hypot(*links.foot.com_m) ** 2,
                                    links.foot.mass_kg * GRAVITY * abs(links.foot.com_m[1])),
        }
        self.t = 0.0
        self.substep = substep_s

    @staticmethod
    def _pendulum(spec: JointSpec, link_inertia: float, gravity_moment: float) -> _Pendulum:
        return _Pendulum(link_inertia + spec.reflected_inertia_kgm2, gravity_moment, spec.viscous_friction_nm_s_rad)

    def advance(self, t_next_s: float) -> None:
        joints = tuple(self.joints.values())
        while self.t < t_next_s - 1e-12:
            dt = min(self.substep, t_next_s - self.t)
            for joint in joints:
                joint.step(dt)
            self.t += dt


class StandJoint(JointActuator):
    def __init__(self, name: str, stand: BenchStand, limit_nm: float) -> None:
        super().__init__(name)
        self.stand = stand
        self.pendulum = stand.joints[name]  # the stand's joints are made once, with the stand
        self.limit = limit_nm
        self.enabled = False
        self.seq = 0

    def start(self) -> None:
        pass

    def stop(self) -> None:
        self.enabled = False

    def enable(self) -> None:
        self.enabled = True

    def disable(self) -> None:
        self.enabled = False
        self.pendulum.torque = 0.0

    def latest(self) -> JointState:
        joint = self.pendulum
        self.seq = seq = self.seq + 1
        t = self.stand.t
        # the makers, not the class calls: the same frozen frames, ~0.6 us less a joint (framework/signals._maker)
        return make_joint_state(self.name, joint.q, joint.qd, joint.torque, make_sample_meta(t, t, seq))

    def command_torque(self, torque_nm: float, now_s: float) -> None:
        if not self.enabled:
            self.pendulum.torque = 0.0
            return
        # max(-limit, min(limit, torque)) without the two builtin calls, choice for choice:
        # min(a, b) is b only if b < a, max(a, b) is b only if b > a (so NaN gives +limit)
        limit = self.limit
        clipped = torque_nm if torque_nm < limit else limit
        self.pendulum.torque = clipped if clipped > -limit else -limit

    def health(self, now_s: float) -> DeviceHealth:
        return make_device_health(self.name, _OK, 0.0, now_s - self.stand.t, self.seq, 0, 0)


class BenchStandService(ServiceBase):
    """The stand as a lockstep service: stepped once per tick, no truth of its own
    (its joints are measured exactly)."""

    name = "bench_stand"

    def __init__(self, stand: BenchStand) -> None:
        super().__init__()
        self.stand = stand

    def step(self, t_next_s: float) -> None:
        self.stand.advance(t_next_s)


def build_standin_hal(device: DeviceSpec, services: ServiceSet) -> HardwareLayer:
    stand = BenchStand(device)
    services.add(BenchStandService(stand))
    joints: dict[str, JointActuator] = {
        "knee": StandJoint("knee", stand, device.joints.knee.torque_limit_nm),
        "ankle": StandJoint("ankle", stand, device.joints.ankle.torque_limit_nm),
    }
    return HardwareLayer(joints=joints)


def open_standin(config: RunConfig, services: ServiceSet) -> HardwareLayer:
    """Mode opener for ``hal.mode: standin``."""
    return build_standin_hal(config.device, services)
