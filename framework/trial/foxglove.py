"""Foxglove 3D replay of a trial record: the robot description, the link frames as
``foxglove.FrameTransforms`` and the ground reaction force at the centre of pressure
as a ``foxglove.SceneUpdate`` arrow (Foxglove's well-known schemas, JSON encoding).

Topics (written by :class:`framework.trial.mcap_io.TrialWriter` when it knows the
device):

- ``/robot_description``: the URDF (``framework.urdf``) as ``{"data": xml}``, schema
  name ``std_msgs/msg/String`` (what Foxglove's URDF layer lists for a topic source);
  the same XML is the attachment ``robot_description.urdf``;
- ``/tf``: ``world -> socket`` (estimated base x, z, pitch), ``socket -> shank`` (knee),
  ``shank -> foot`` (ankle); frame ids are the URDF's link names;
- ``/grf``: the ground force on the foot (``est_ground``: fx, fz; a NaN fx, as from the
  insole, is drawn as 0) at the insole CoP, 1 mm per N; no arrow below ``MIN_FORCE_N``.

Published at ``rate_hz`` (default 50 Hz, enough to replay smoothly) on the loop clock.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from framework.config.device import DeviceSpec
from framework.urdf import FOOT, SHANK, SOCKET, device_urdf

WORLD = "world"
TF_TOPIC, GRF_TOPIC, DESCRIPTION_TOPIC = "/tf", "/grf", "/robot_description"
URDF_ATTACHMENT = "robot_description.urdf"
ARROW_M_PER_N = 0.001
MIN_FORCE_N = 20.0

_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3 = {"title": "foxglove.Vector3", "type": "object",
         "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"title": "foxglove.Quaternion", "type": "object",
         "properties": {k: {"type": "number"} for k in "xyzw"}}
_COLOR = {"title": "foxglove.Color", "type": "object",
          "properties": {k: {"type": "number"} for k in "rgba"}}
FRAME_TRANSFORMS_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransforms", "type": "object",
    "properties": {"transforms": {"type": "array", "items": {
        "title": "foxglove.FrameTransform", "type": "object",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _VEC3,
                       "rotation": _QUAT}}}}}
SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.SceneUpdate", "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"title": "foxglove.SceneEntityDeletion",
                                                 "type": "object"}},
        "entities": {"type": "array", "items": {
            "title": "foxglove.SceneEntity", "type": "object",
            "properties": {
                "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
                "frame_locked": {"type": "boolean"},
                "arrows": {"type": "array", "items": {
                    "title": "foxglove.ArrowPrimitive", "type": "object",
                    "properties": {"pose": {"title": "foxglove.Pose", "type": "object",
                                            "properties": {"position": _VEC3,
                                                           "orientation": _QUAT}},
                                   "shaft_length": {"type": "number"},
                                   "shaft_diameter": {"type": "number"},
                                   "head_length": {"type": "number"},
                                   "head_diameter": {"type": "number"},
                                   "color": _COLOR}}}}}}}}
STRING_SCHEMA: dict[str, Any] = {"title": "std_msgs/msg/String", "type": "object",
                                 "properties": {"data": {"type": "string"}}}


def _stamp(log_time_ns: int) -> dict[str, int]:
    return {"sec": log_time_ns // 1_000_000_000, "nsec": log_time_ns % 1_000_000_000}


def _quat_y(theta: float) -> dict[str, float]:
    """Rotation about +y by ``theta`` (the project's pitch sense)."""
    return {"x": 0.0, "y": math.sin(theta / 2), "z": 0.0, "w": math.cos(theta / 2)}


def _rot_y(theta: float, x: float, z: float) -> tuple[float, float]:
    c, s = math.cos(theta), math.sin(theta)
    return x * c + z * s, -x * s + z * c


class FoxgloveScene:
    """Turns tick blocks into the 3D topics' messages for one device."""

    def __init__(self, device: DeviceSpec, rate_hz: float = 50.0) -> None:
        if rate_hz <= 0:
            raise ValueError(f"foxglove rate_hz must be > 0, got {rate_hz}")
        self.device = device
        self.period_s = 1.0 / rate_hz
        self.urdf = device_urdf(device)
        self._next_t: float | None = None

    def description_message(self) -> bytes:
        return json.dumps({"data": self.urdf}).encode()

    def pick(self, t_s: np.ndarray) -> list[int]:
        """Indices of the block's ticks to draw (one per period of the loop clock)."""
        chosen = []
        for i, t in enumerate(t_s.tolist()):
            if not math.isfinite(t):
                continue
            if self._next_t is None or t >= self._next_t - 1e-9:
                chosen.append(i)
                base = t if self._next_t is None else self._next_t
                self._next_t = base + self.period_s
                if self._next_t <= t:  # a gap: restart the grid here
                    self._next_t = t + self.period_s
        return chosen

    def transforms(self, tick: np.void, log_time_ns: int) -> dict[str, Any]:
        q = [float(v) for v in tick["q"]]
        x, z, pitch, knee, ankle = (v if math.isfinite(v) else 0.0 for v in q)
        links = self.device.links
        stamp = _stamp(log_time_ns)

        def tf(parent: str, child: str, tx: float, tz: float, theta: float) -> dict[str, Any]:
            return {"timestamp": stamp, "parent_frame_id": parent, "child_frame_id": child,
                    "translation": {"x": tx, "y": 0.0, "z": tz}, "rotation": _quat_y(theta)}

        return {"transforms": [tf(WORLD, SOCKET, x, z, pitch),
                               tf(SOCKET, SHANK, 0.0, -links.socket.length_m, knee),
                               tf(SHANK, FOOT, 0.0, -links.shank.length_m, -ankle)]}

    def cop_world(self, tick: np.void) -> tuple[float, float]:
        """World (x, z) of the insole CoP on the sole plane."""
        x, z, pitch, knee, ankle = (float(v) if math.isfinite(float(v)) else 0.0 for v in tick["q"])
        links = self.device.links
        dx, dz = _rot_y(pitch, 0.0, -links.socket.length_m)
        ex, ez = _rot_y(pitch + knee, 0.0, -links.shank.length_m)
        cop_x = float(tick["insole_cop_m"][0])
        cop_x = cop_x if math.isfinite(cop_x) else 0.0
        fx, fz = _rot_y(pitch + knee - ankle, cop_x, -self.device.foot.ankle_height_m)
        return x + dx + ex + fx, z + dz + ez + fz

    def grf(self, tick: np.void, log_time_ns: int) -> dict[str, Any]:
        force_x, force_z = float(tick["est_ground"][0]), float(tick["est_ground"][1])
        force_x = force_x if math.isfinite(force_x) else 0.0
        force_z = force_z if math.isfinite(force_z) else 0.0
        magnitude = math.hypot(force_x, force_z)
        arrows = []
        if magnitude >= MIN_FORCE_N:
            px, pz = self.cop_world(tick)
            alpha = math.atan2(-force_z, force_x)  # rotates the arrow's +x onto the force
            length = magnitude * ARROW_M_PER_N
            arrows.append({"pose": {"position": {"x": px, "y": 0.0, "z": pz},
                                    "orientation": _quat_y(alpha)},
                           "shaft_length": 0.8 * length, "shaft_diameter": 0.012,
                           "head_length": 0.2 * length, "head_diameter": 0.03,
                           "color": {"r": 0.85, "g": 0.1, "b": 0.1, "a": 0.9}})
        return {"deletions": [], "entities": [{"timestamp": _stamp(log_time_ns), "frame_id": WORLD,
                                               "id": "grf", "frame_locked": False,
                                               "arrows": arrows}]}
