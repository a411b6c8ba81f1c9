"""URDF of a device (``prosthesis model urdf DEVICE``): the socket link (load cell and
knee housing, with a visual of the socket shell above the interface), the shank and the
foot, the knee and ankle joints, and the sensor and contact frames as fixed links.

The kinematics and inertias are those of :func:`framework.model.build_pinocchio_model`
(same axes: knee about +y with flexion positive, ankle about -y with dorsiflexion
positive; link frames at the joint axes, x forward, z up). Inertia: the device file
gives the pitch inertia; the other two axes get the same value, as the model does.
Visuals are primitives only (no mesh files), so the URDF is self-contained.
"""

from __future__ import annotations

from xml.sax.saxutils import quoteattr

from framework.config.device import DeviceSpec, LinkSpec

#: URDF link names; also the frame ids of the record's foxglove.FrameTransforms
SOCKET, SHANK, FOOT = "socket", "shank", "foot"
SOCKET_SHELL_LENGTH_M = 0.25  # visual only: the socket shell around the residual limb


def _inertial(link: LinkSpec) -> str:
    i = link.inertia_kgm2
    x, z = link.com_m
    return (f'    <inertial>\n      <origin xyz="{x!r} 0 {z!r}" rpy="0 0 0"/>\n'
            f'      <mass value="{link.mass_kg!r}"/>\n'
            f'      <inertia ixx="{i!r}" ixy="0" ixz="0" iyy="{i!r}" iyz="0" izz="{i!r}"/>\n'
            f'    </inertial>\n')


def _visual(geometry: str, x: float, z: float, rgba: str, name: str) -> str:
    return (f'    <visual name="{name}">\n      <origin xyz="{x!r} 0 {z!r}" rpy="0 0 0"/>\n'
            f'      <geometry>{geometry}</geometry>\n'
            f'      <material name="{name}_material"><color rgba="{rgba}"/></material>\n'
            f'    </visual>\n')


def _fixed(name: str, parent: str, x: float, z: float, pitch: float = 0.0) -> str:
    return (f'  <link name="{name}"/>\n'
            f'  <joint name="{name}_mount" type="fixed">\n'
            f'    <parent link="{parent}"/><child link="{name}"/>\n'
            f'    <origin xyz="{x!r} 0 {z!r}" rpy="0 {pitch!r} 0"/>\n  </joint>\n')


def device_urdf(device: DeviceSpec) -> str:
    links = device.links
    foot = device.foot
    length = foot.toe_x_m - foot.heel_x_m
    knee, ankle = device.joints.knee, device.joints.ankle
    parents = {"socket": SOCKET, "shank": SHANK, "foot": FOOT}
    for mount in (device.load_cell, device.imu):
        if mount.link not in parents:
            raise ValueError(f"sensor mount link '{mount.link}' is not one of {sorted(parents)}")
    parts = [
        '<?xml version="1.0"?>\n',
        f'<robot name={quoteattr(device.name)}>\n',
        f'  <!-- {device.description} (prosthesis-control, framework/urdf.py) -->\n',
        f'  <link name="{SOCKET}">\n', _inertial(links.socket),
        _visual(f'<cylinder radius="0.06" length="{SOCKET_SHELL_LENGTH_M!r}"/>', 0.0,
                SOCKET_SHELL_LENGTH_M / 2, "0.85 0.75 0.65 0.6", "socket_shell"),
        _visual(f'<box size="0.07 0.07 {links.socket.length_m!r}"/>', 0.0,
                -links.socket.length_m / 2, "0.3 0.3 0.35 1", "knee_housing"),
        '  </link>\n',
        f'  <link name="{SHANK}">\n', _inertial(links.shank),
        _visual(f'<cylinder radius="0.02" length="{links.shank.length_m!r}"/>', 0.0,
                -links.shank.length_m / 2, "0.6 0.6 0.65 1", "pylon"),
        '  </link>\n',
        f'  <link name="{FOOT}">\n', _inertial(links.foot),
        _visual(f'<box size="{length!r} 0.09 0.02"/>', (foot.toe_x_m + foot.heel_x_m) / 2,
                -foot.ankle_height_m + 0.01, "0.2 0.2 0.25 1", "foot_plate"),
        '  </link>\n',
        f'  <joint name="knee" type="revolute">\n    <parent link="{SOCKET}"/><child link="{SHANK}"/>\n'
        f'    <origin xyz="0 0 {-links.socket.length_m!r}" rpy="0 0 0"/>\n    <axis xyz="0 1 0"/>\n'
        f'    <limit lower="{knee.position_min_rad!r}" upper="{knee.position_max_rad!r}" '
        f'effort="{knee.torque_limit_nm!r}" velocity="{knee.velocity_max_rad_s!r}"/>\n'
        f'    <dynamics damping="{knee.viscous_friction_nm_s_rad!r}" friction="{knee.coulomb_friction_nm!r}"/>\n'
        '  </joint>\n',
        f'  <joint name="ankle" type="revolute">\n    <parent link="{SHANK}"/><child link="{FOOT}"/>\n'
        f'    <origin xyz="0 0 {-links.shank.length_m!r}" rpy="0 0 0"/>\n    <axis xyz="0 -1 0"/>\n'
        f'    <limit lower="{ankle.position_min_rad!r}" upper="{ankle.position_max_rad!r}" '
        f'effort="{ankle.torque_limit_nm!r}" velocity="{ankle.velocity_max_rad_s!r}"/>\n'
        f'    <dynamics damping="{ankle.viscous_friction_nm_s_rad!r}" friction="{ankle.coulomb_friction_nm!r}"/>\n'
        '  </joint>\n',
        _fixed("load_cell", parents[device.load_cell.link], device.load_cell.x_m,
               device.load_cell.z_m, device.load_cell.pitch_rad),
        _fixed("imu", parents[device.imu.link], device.imu.x_m, device.imu.z_m, device.imu.pitch_rad),
        _fixed("heel", FOOT, foot.heel_x_m, -foot.ankle_height_m),
        _fixed("toe", FOOT, foot.toe_x_m, -foot.ankle_height_m),
        _fixed("sole", FOOT, 0.0, -foot.ankle_height_m),
        '</robot>\n',
    ]
    return "".join(parts)
