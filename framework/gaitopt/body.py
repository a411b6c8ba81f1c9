"""Segment model of the planar amputee-prosthesis biped (the paper's section IV model).

Human segments follow Winter's anthropometric table (REFERENCE_DATA.md section 2; Winter,
*Biomechanics and Motor Control of Human Movement*, table 4.1): mass as a fraction of body mass,
COM and radius of gyration as fractions of the segment length from the proximal end, lengths from
the joint heights as fractions of the height H. The residual thigh's length is the simulator's
(:meth:`framework.gaitfit.NormativeLeg.default_upper_length`, the function the scripted human and
the phase contract use); the prosthesis links come from the device file.

The tree is described once (:class:`PlanarTree`) and both the CasADi dynamics and the Pinocchio
model are built from that description, so they cannot disagree on geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

from framework.config.device import DeviceSpec
from framework.config.subject import SubjectSpec
from framework.gaitfit import NormativeLeg

#: Winter's table (REFERENCE_DATA section 2): (mass fraction, COM fraction, k fraction).
WINTER_THIGH = (0.100, 0.433, 0.323)
WINTER_SHANK = (0.0465, 0.433, 0.302)
#: Foot: Winter's foot COM and k refer to the ankle -> metatarsal II length, not the foot length.
WINTER_FOOT = (0.0145, 0.50, 0.475)
#: Head-arms-trunk, greater trochanter -> glenohumeral joint (Winter table 4.1) [verify].
WINTER_HAT = (0.678, 0.626, 0.496)
#: Joint heights (fractions of H): hip, knee, ankle (REFERENCE_DATA section 2); shoulder 0.818 H
#: (Winter fig. 4.1) [verify].
HIP_H, KNEE_H, ANKLE_H, SHOULDER_H = 0.530, 0.285, 0.039, 0.818
FOOT_LENGTH_H = 0.152
#: Where the ankle sits along the human foot (heel at -0.25 L, toe tip at +0.75 L) and the
#: metatarsal II head (0.70 L from the heel) [verify]: typical adult foot proportions.
HEEL_FRACTION = 0.25
METATARSAL_FRACTION = 0.70

#: Generalised coordinates of the biped (floating base at the hip joint centre, torso pitch).
COORDINATES: tuple[str, ...] = (
    "base_x", "base_z", "torso_pitch",
    "human_hip", "human_knee", "human_ankle",
    "residual_hip", "prosthesis_knee", "prosthesis_ankle",
)
NQ = len(COORDINATES)
ACTUATED: tuple[str, ...] = COORDINATES[3:]
IDX = {name: i for i, name in enumerate(COORDINATES)}


@dataclass(frozen=True)
class Body:
    name: str
    mass_kg: float
    com_m: tuple[float, float]     # (x, z) in the joint's frame
    inertia_kgm2: float            # pitch inertia about the COM


@dataclass(frozen=True)
class TreeJoint:
    """One revolute joint about ``axis_sign`` * y (the base is joint 0, not listed)."""

    name: str
    parent: int                    # index into PlanarTree.joints + 1 (0 = base)
    axis_sign: float               # +1: about +y, -1: about -y
    origin_m: tuple[float, float]  # (x, z) in the parent's frame
    #: Reflected rotor inertia (rotor x ratio^2) on this joint's coordinate: a geared motor
    #: turns ratio times faster than the joint, so it adds to D's diagonal (0: no motor).
    armature_kgm2: float = 0.0


@dataclass(frozen=True)
class Frame:
    name: str
    joint: int                     # 0 = base, i = joints[i - 1]
    point_m: tuple[float, float]


@dataclass(frozen=True)
class PlanarTree:
    joints: tuple[TreeJoint, ...]
    bodies: tuple[tuple[int, Body], ...]   # (joint index, body), joint 0 = base
    frames: tuple[Frame, ...]
    foot_heel_x: dict[str, float]          # per side ("human", "prosthesis")
    foot_toe_x: dict[str, float]

    @property
    def total_mass_kg(self) -> float:
        return sum(b.mass_kg for _, b in self.bodies)

    def frame(self, name: str) -> Frame:
        for f in self.frames:
            if f.name == name:
                return f
        raise KeyError(f"no frame '{name}' (known: {[f.name for f in self.frames]})")


@dataclass(frozen=True)
class Segments:
    """Lengths (m), masses (kg) and the resulting tree."""

    torso_length_m: float
    thigh_length_m: float
    shank_length_m: float
    ankle_height_m: float
    foot_length_m: float
    residual_thigh_length_m: float
    tree: PlanarTree


def _segment(name: str, mass_kg: float, length: float, com_frac: float, k_frac: float,
             direction: float = -1.0) -> Body:
    """A segment along the frame's z axis (down for legs, up for the torso)."""
    return Body(name, mass_kg, (0.0, direction * com_frac * length), mass_kg * (k_frac * length) ** 2)


def biped_segments(subject: SubjectSpec, device: DeviceSpec, armature: bool = False) -> Segments:
    """The biped of ``subject`` wearing ``device`` (section IV of the paper). ``armature``: the
    prosthesis knee and ankle carry their motors' reflected inertia (the device file's rotor
    x ratio^2, as the simulated plant and the knee QP's model have it; the optimiser's default,
    ``GaitOptOptions.armature``); False: the links only (the bodies; the biped simulated human
    takes its human part from this tree, and the gaits of passes 1-2)."""
    h, m = subject.height_m, subject.mass_kg
    l_torso = (SHOULDER_H - HIP_H) * h
    l_thigh = (HIP_H - KNEE_H) * h
    l_shank = (KNEE_H - ANKLE_H) * h
    h_ankle = ANKLE_H * h
    l_foot = FOOT_LENGTH_H * h
    heel_x = -HEEL_FRACTION * l_foot
    toe_x = (1.0 - HEEL_FRACTION) * l_foot
    meta_x = (METATARSAL_FRACTION - HEEL_FRACTION) * l_foot
    # Winter's foot segment: lateral malleolus -> metatarsal II head; COM at its midpoint.
    foot_seg = (meta_x**2 + h_ankle**2) ** 0.5
    foot_mass = WINTER_FOOT[0] * m
    foot = Body("human_foot", foot_mass, (0.5 * meta_x, -0.5 * h_ankle),
                foot_mass * (WINTER_FOOT[2] * foot_seg) ** 2)
    l_res = NormativeLeg.default_upper_length(subject, device)
    # The residual thigh is a thigh cut at the socket: mass in proportion to its length.
    res_mass = WINTER_THIGH[0] * m * min(1.0, l_res / l_thigh)
    links = device.links
    jk, ja = device.joints.knee, device.joints.ankle
    arm_knee, arm_ankle = (jk.reflected_inertia_kgm2, ja.reflected_inertia_kgm2) if armature else (0.0, 0.0)

    def dev(name: str, spec_name: str) -> Body:
        s = getattr(links, spec_name)
        return Body(name, s.mass_kg, (s.com_m[0], s.com_m[1]), s.inertia_kgm2)

    joints = (
        TreeJoint("human_hip", 0, -1.0, (0.0, 0.0)),
        TreeJoint("human_knee", 1, 1.0, (0.0, -l_thigh)),
        TreeJoint("human_ankle", 2, -1.0, (0.0, -l_shank)),
        TreeJoint("residual_hip", 0, -1.0, (0.0, 0.0)),
        TreeJoint("prosthesis_knee", 4, 1.0, (0.0, -l_res - links.socket.length_m), arm_knee),
        TreeJoint("prosthesis_ankle", 5, -1.0, (0.0, -links.shank.length_m), arm_ankle),
    )
    sock = links.socket
    bodies = (
        (0, _segment("torso", WINTER_HAT[0] * m, l_torso, WINTER_HAT[1], WINTER_HAT[2], +1.0)),
        (1, _segment("human_thigh", WINTER_THIGH[0] * m, l_thigh, WINTER_THIGH[1], WINTER_THIGH[2])),
        (2, _segment("human_shank", WINTER_SHANK[0] * m, l_shank, WINTER_SHANK[1], WINTER_SHANK[2])),
        (3, foot),
        (4, _segment("residual_thigh", res_mass, l_res, WINTER_THIGH[1], WINTER_THIGH[2])),
        # The socket is rigid to the residual thigh (the paper's fixed joint q_f).
        (4, Body("socket", sock.mass_kg, (sock.com_m[0], sock.com_m[1] - l_res), sock.inertia_kgm2)),
        (5, dev("prosthesis_shank", "shank")),
        (6, dev("prosthesis_foot", "foot")),
    )
    hp = device.foot.ankle_height_m
    frames = (
        Frame("hip", 0, (0.0, 0.0)),
        Frame("human_sole", 3, (0.0, -h_ankle)),
        Frame("human_heel", 3, (heel_x, -h_ankle)),
        Frame("human_toe", 3, (toe_x, -h_ankle)),
        Frame("socket", 4, (0.0, -l_res)),
        Frame("prosthesis_sole", 6, (0.0, -hp)),
        Frame("prosthesis_heel", 6, (device.foot.heel_x_m, -hp)),
        Frame("prosthesis_toe", 6, (device.foot.toe_x_m, -hp)),
    )
    tree = PlanarTree(joints, bodies, frames,
                      foot_heel_x={"human": heel_x, "prosthesis": device.foot.heel_x_m},
                      foot_toe_x={"human": toe_x, "prosthesis": device.foot.toe_x_m})
    return Segments(l_torso, l_thigh, l_shank, h_ankle, l_foot, l_res, tree)
