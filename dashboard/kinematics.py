"""Planar forward kinematics of the prosthesis chain, for drawing only.

Uses the device file's link lengths and the estimated coordinates
(base x, z, pitch, knee, ankle). Rotation by +pitch moves a hanging limb
backward and knee flexion is positive in the same sense; ankle dorsiflexion
is positive, so it turns the foot the other way (toes up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from framework.config.device import DeviceSpec


@dataclass(frozen=True)
class LegPose:
    """Points in the world sagittal plane (x forward, z up), metres."""

    socket: np.ndarray
    knee: np.ndarray
    ankle: np.ndarray
    heel: np.ndarray
    toe: np.ndarray
    foot_angle_rad: float

    def sole_point(self, device: DeviceSpec, x_foot_m: float) -> np.ndarray:
        """A point on the sole, ``x_foot_m`` forward of the ankle in the foot frame."""
        return self.ankle + _rot(self.foot_angle_rad, x_foot_m, -device.foot.ankle_height_m)


def _rot(angle: float, x: float, z: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([x * c + z * s, -x * s + z * c])


def leg_pose(device: DeviceSpec, q: np.ndarray) -> LegPose:
    """Forward kinematics for ``q`` = (base_x, base_z, pitch, knee, ankle)."""
    bx, bz, pitch, knee, ankle = (float(v) for v in q)
    socket = np.array([bx, bz])
    knee_pt = socket + _rot(pitch, 0.0, -device.links.socket.length_m)
    shank_angle = pitch + knee
    ankle_pt = knee_pt + _rot(shank_angle, 0.0, -device.links.shank.length_m)
    foot_angle = shank_angle - ankle
    h = device.foot.ankle_height_m
    heel = ankle_pt + _rot(foot_angle, device.foot.heel_x_m, -h)
    toe = ankle_pt + _rot(foot_angle, device.foot.toe_x_m, -h)
    return LegPose(socket, knee_pt, ankle_pt, heel, toe, foot_angle)


def standing_q(device: DeviceSpec) -> np.ndarray:
    """Leg straight, foot flat on the ground (z = 0)."""
    height = (device.links.socket.length_m + device.links.shank.length_m
              + device.foot.ankle_height_m)
    return np.array([0.0, height, 0.0, 0.0, 0.0])
