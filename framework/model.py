"""Pinocchio model of the prosthesis equivalent subsystem (paper section II).

The subsystem is planar: a floating base at the socket (prismatic x, prismatic z,
revolute pitch about +y), then the knee (revolute about +y, flexion positive) and
the ankle (revolute about -y, dorsiflexion positive). ``q`` is ordered as
:data:`framework.signals.SUBSYSTEM_COORDINATES`; nq = nv = 5.

:class:`DeviceModel` evaluates, per tick and into preallocated arrays, the terms of

    D(q) qdd + H(q, qd) = B u + J_h^T F_g + J_f^T F_f

where ``F_g`` is the planar ground wrench (fx, fz, my about +y) at the ``sole``
point and ``F_f`` the planar socket wrench at the ``socket`` frame, both in world
axes. Reflected rotor inertia is not part of the rigid-body model; see
:func:`armature`. Conventions: ``docs/conventions.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import pinocchio as pin

from framework.config.device import DeviceSpec, LinkSpec, MountSpec
from framework.signals import SUBSYSTEM_COORDINATES, FloatArray

#: Operational frames every model has, in this order.
FRAME_NAMES: tuple[str, ...] = ("socket", "load_cell", "imu", "knee", "ankle", "heel", "toe", "sole")
#: Rows of a 6D LOCAL_WORLD_ALIGNED Jacobian that are planar (vx, vz, wy): slice, not fancy index.
PLANAR_ROWS = slice(0, 6, 2)
GRAVITY_M_S2 = 9.81
NQ = len(SUBSYSTEM_COORDINATES)
KNEE_INDEX = SUBSYSTEM_COORDINATES.index("knee")
ANKLE_INDEX = SUBSYSTEM_COORDINATES.index("ankle")
BASE_SLICE = slice(0, 3)
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
# compute's calls bound once (a module attribute lookup each, ~20-40 ns, nine per tick)
_crba, _nle, _jac_tv = pin.crba, pin.nonLinearEffects, pin.computeJointJacobiansTimeVariation
_placements, _frame_jac, _frame_jac_tv = (pin.updateFramePlacements, pin.getFrameJacobian,
                                          pin.getFrameJacobianTimeVariation)
_add, _dot = np.add, np.dot


@dataclass(frozen=True, slots=True)
class ModelFrames:
    """Pinocchio frame ids of the operational frames."""

    socket: int
    load_cell: int
    imu: int
    knee: int
    ankle: int
    heel: int
    toe: int
    sole: int

    def as_dict(self) -> dict[str, int]:
        return {f.name: int(getattr(self, f.name)) for f in fields(self)}


def _inertia(link: LinkSpec) -> pin.Inertia:
    # Planar motion only sees the pitch (yy) inertia; the other axes get the same
    # value so the 3D inertia stays physically valid (triangle inequality).
    i = link.inertia_kgm2
    com = np.array([link.com_m[0], 0.0, link.com_m[1]])
    return pin.Inertia(link.mass_kg, com, np.diag([i, i, i]))


def _placement(x: float, z: float, pitch: float = 0.0) -> pin.SE3:
    return pin.SE3(pin.utils.rotate("y", pitch), np.array([x, 0.0, z]))


def _mount_parent(mount: MountSpec, joints: dict[str, int]) -> int:
    if mount.link not in joints:
        raise ValueError(f"sensor mount link '{mount.link}' is not one of {sorted(joints)}")
    return joints[mount.link]


def build_pinocchio_model(device: DeviceSpec) -> tuple[pin.Model, ModelFrames]:
    """The planar equivalent subsystem of ``device`` (no rotor inertia)."""
    links = device.links
    model = pin.Model()
    model.name = device.name
    model.gravity = pin.Motion(np.array([0.0, 0.0, -GRAVITY_M_S2, 0.0, 0.0, 0.0]))
    ident = pin.SE3.Identity()
    jx = model.addJoint(0, pin.JointModelPX(), ident, "base_x")
    jz = model.addJoint(jx, pin.JointModelPZ(), ident, "base_z")
    jp = model.addJoint(jz, pin.JointModelRY(), ident, "base_pitch")
    model.appendBodyToJoint(jp, _inertia(links.socket), ident)
    jk = model.addJoint(jp, pin.JointModelRY(), _placement(0.0, -links.socket.length_m), "knee")
    model.appendBodyToJoint(jk, _inertia(links.shank), ident)
    ja = model.addJoint(jk, pin.JointModelRevoluteUnaligned(np.array([0.0, -1.0, 0.0])),
                        _placement(0.0, -links.shank.length_m), "ankle")
    model.appendBodyToJoint(ja, _inertia(links.foot), ident)
    for name, jid in (("knee", jk), ("ankle", ja)):
        spec = getattr(device.joints, name)
        idx = model.joints[jid].idx_q
        model.lowerPositionLimit[idx] = spec.position_min_rad
        model.upperPositionLimit[idx] = spec.position_max_rad
        model.velocityLimit[idx] = spec.velocity_max_rad_s
        model.effortLimit[idx] = spec.torque_limit_nm
    joints = {"socket": jp, "shank": jk, "foot": ja}
    h = device.foot.ankle_height_m
    specs: dict[str, tuple[int, pin.SE3]] = {
        "socket": (jp, ident),
        "load_cell": (_mount_parent(device.load_cell, joints),
                      _placement(device.load_cell.x_m, device.load_cell.z_m, device.load_cell.pitch_rad)),
        "imu": (_mount_parent(device.imu, joints),
                _placement(device.imu.x_m, device.imu.z_m, device.imu.pitch_rad)),
        "knee": (jk, ident),
        "ankle": (ja, ident),
        "heel": (ja, _placement(device.foot.heel_x_m, -h)),
        "toe": (ja, _placement(device.foot.toe_x_m, -h)),
        "sole": (ja, _placement(0.0, -h)),
    }
    ids: dict[str, int] = {}
    for name in FRAME_NAMES:
        parent, placement = specs[name]
        ids[name] = model.addFrame(pin.Frame(name, parent, placement, pin.FrameType.OP_FRAME))
    if model.nq != NQ or model.nv != NQ:
        raise AssertionError(f"subsystem model has nq={model.nq}, nv={model.nv}; expected {NQ}")
    return model, ModelFrames(**ids)


def armature(device: DeviceSpec) -> FloatArray:
    """Reflected rotor inertia (rotor x ratio^2) per generalised coordinate (zero on the base)."""
    out = np.zeros(NQ)
    out[KNEE_INDEX] = device.joints.knee.reflected_inertia_kgm2
    out[ANKLE_INDEX] = device.joints.ankle.reflected_inertia_kgm2
    return out


def actuation_matrix() -> FloatArray:
    """B (5x2): knee and ankle torques act on their own coordinates."""
    b = np.zeros((NQ, 2))
    b[KNEE_INDEX, 0] = 1.0
    b[ANKLE_INDEX, 1] = 1.0
    return b


def planar_pose(placement: pin.SE3) -> tuple[float, float, float]:
    """(x, z, pitch) of an SE3 whose rotation is about y."""
    r = placement.rotation
    t = placement.translation
    return float(t[0]), float(t[2]), float(np.arctan2(r[0, 2], r[0, 0]))


class DeviceModel:
    """Per-tick model terms with preallocated outputs.

    Call :meth:`compute` once per tick, then read ``D``, ``H``, ``B``, ``J_f``,
    ``J_h``, ``Jdot_h_qd`` and :meth:`pose`. Arrays are owned by the model and
    overwritten by the next ``compute``; copy them to keep them.
    ``include_armature`` adds the reflected rotor inertia to the diagonal of D.
    """

    def __init__(self, device: DeviceSpec, include_armature: bool = False) -> None:
        self.device = device
        self.model, self.frames = build_pinocchio_model(device)
        self.data = self.model.createData()
        self.include_armature = include_armature
        self.armature = armature(device)
        self.D = np.zeros((NQ, NQ))
        self.H = np.zeros(NQ)
        self.B = actuation_matrix()
        self.J_f = np.zeros((3, NQ))
        self.J_h = np.zeros((3, NQ))
        self.Jdot_h_qd = np.zeros(3)
        self._lower = np.tril_indices(NQ, -1)
        self._diag = np.diag_indices(NQ)
        self._q = np.zeros(NQ)
        self._qd = np.zeros(NQ)
        self._zero = np.zeros(NQ)
        # Per-tick fast path (REFERENCE_DATA section 7): ids and the reference frame as plain
        # attributes, and the symmetrisation only for Pinocchio versions whose crba leaves the
        # lower triangle.
        # D = crba + diag(armature) in one add: the off-diagonal entries add -0.0, which is
        # the exact identity in IEEE arithmetic (x + -0.0 == x bit for bit, -0.0 included)
        self._armature_add = np.full((NQ, NQ), -0.0)
        self._armature_add[np.diag_indices(NQ)] = self.armature
        self._socket_id = int(self.frames.socket)
        self._sole_id = int(self.frames.sole)
        self._crba_fills_lower = self._probe_crba_symmetry()
        #: True when J_f is the constant [I3 0] (socket frame at the base origin): set once here.
        self.jf_constant = self._jf_constant = self._socket_is_base_origin()
        if self._jf_constant:
            self.J_f[:, BASE_SLICE] = np.eye(3)  # J_f = [I3 0] at every q (see _socket_is_base_origin)

    def _probe_crba_symmetry(self) -> bool:
        q = pin.randomConfiguration(self.model, -np.ones(NQ), np.ones(NQ))
        m = pin.crba(self.model, self.data, q)
        full = bool(np.array_equal(m, m.T))
        self.data.M[:] = 0.0
        return full

    def write_terms_into(self, d: FloatArray | None = None, j_h: FloatArray | None = None) -> None:
        """From now on :meth:`compute` writes D into ``d`` and J_h into ``j_h`` (arrays or
        views the caller owns, e.g. blocks of its QP's matrices), and ``D`` / ``J_h`` are
        those arrays: the caller's per-tick copies go away."""
        for name, out, shape in (("D", d, (NQ, NQ)), ("J_h", j_h, (3, NQ))):
            if out is None:
                continue
            if out.shape != shape or out.dtype != np.float64:
                raise ValueError(f"{name} buffer must be {shape} float64, got {out.shape} {out.dtype}")
            out[:] = getattr(self, name)
            setattr(self, name, out)

    @property
    def total_mass_kg(self) -> float:
        return float(sum(inertia.mass for inertia in self.model.inertias))

    def _socket_is_base_origin(self) -> bool:
        # The socket frame sits at the origin of the base pitch joint (x, z, pitch in world
        # axes), so its planar Jacobian is constant: skip one Pinocchio call per tick.
        frame = self.model.frames[self._socket_id]
        pitch_joint = self.model.getJointId("base_pitch")
        return bool(frame.parentJoint == pitch_joint and frame.placement.isIdentity())

    def compute(self, q: FloatArray, qd: FloatArray) -> None:
        """Evaluate every term at (q, qd)."""
        model, data, qv, vv = self.model, self.data, self._q, self._qd
        qv[:] = q  # slice assignment: cheaper than np.copyto for arrays this small
        vv[:] = qd
        d = self.D
        if self.include_armature:
            _add(_crba(model, data, qv), self._armature_add, out=d)
        else:
            d[:] = _crba(model, data, qv)
        if not self._crba_fills_lower:
            d[self._lower] = d.T[self._lower]  # crba filled the upper triangle only
        self.H[:] = _nle(model, data, qv, vv)
        _jac_tv(model, data, qv, vv)
        _placements(model, data)
        sole = self._sole_id
        if not self._jf_constant:
            self.J_f[:] = _frame_jac(model, data, self._socket_id, _LWA)[PLANAR_ROWS]
        self.J_h[:] = _frame_jac(model, data, sole, _LWA)[PLANAR_ROWS]
        _dot(_frame_jac_tv(model, data, sole, _LWA)[PLANAR_ROWS], vv, out=self.Jdot_h_qd)

    def pose(self, frame: str) -> tuple[float, float, float]:
        """(x, z, pitch) of a frame in the world, from the last :meth:`compute`."""
        fid = getattr(self.frames, frame)
        return planar_pose(self.data.oMf[fid])

    def poses(self) -> dict[str, tuple[float, float, float]]:
        return {name: self.pose(name) for name in FRAME_NAMES}

    def frame_jacobian(self, frame: str) -> FloatArray:
        """Planar (x, z, pitch) Jacobian of any frame, from the last :meth:`compute` (allocates)."""
        fid = getattr(self.frames, frame)
        return np.array(pin.getFrameJacobian(self.model, self.data, fid, _LWA)[PLANAR_ROWS])

    def frame_jdot_qd(self, frame: str) -> FloatArray:
        """Jdot qd of a frame (classical acceleration at zero qdd), from the last compute."""
        fid = getattr(self.frames, frame)
        dj = pin.getFrameJacobianTimeVariation(self.model, self.data, fid, _LWA)[PLANAR_ROWS]
        return np.asarray(dj @ self._qd)

    def forward_kinematics(self, q: FloatArray) -> None:
        """Placements and Jacobians only (no dynamics): for estimation's inverse kinematics.
        Afterwards :meth:`pose` and :meth:`frame_jacobian` are valid at ``q``."""
        self._q[:] = q
        pin.computeJointJacobians(self.model, self.data, self._q)
        pin.updateFramePlacements(self.model, self.data)

    def forward_dynamics(self, q: FloatArray, qd: FloatArray, tau: FloatArray) -> FloatArray:
        """qdd = D^-1 (tau - H) for a generalised force ``tau`` (5,), armature included if set."""
        self.compute(q, qd)
        return np.asarray(np.linalg.solve(self.D, tau - self.H))


#: The drive's velocity estimate: position difference over this window (a drive setting; 1 ms
#: is the encoder model's, framework/config/sim.py EncoderModelConfig); with the encoder's
#: resolution it gives the velocity quantum that sets :class:`JointFriction`'s smooth sign.
DRIVE_VELOCITY_WINDOW_S = 0.001


@dataclass(frozen=True, slots=True)
class JointFriction:
    """Joint friction and gear losses as a controller may model them (``friction_model:
    device``, docs/decisions/control.md "Friction in the QP's model"): per joint (knee, ankle)
    the device file's no-load Coulomb ``c`` and viscous ``b`` friction and the load-dependent
    loss ``(1 - efficiency) |u|``, the form the bench stand identifies. The resistance is

        tau_f = b qd + (c + (1 - eta) |u|) tanh(qd / v_s)

    (it enters the dynamics as ``D qdd + H + tau_f = B u + ...``, so it is added to H). The
    smooth sign's width ``v_s`` is the joint's velocity quantum: one motor encoder count per
    drive velocity window, 2 pi / (counts x gear) / window. Below it the measured velocity's
    sign is noise, and in the stick regime the friction is undetermined within +-c (Karnopp
    1985; Olsson et al. 1998, "Friction models and friction compensation"): a hard sign there
    switches the compensation on quantisation noise, a boundary layer of the measurement's
    resolution does not. Not fitted to the plant."""

    coulomb_nm: tuple[float, float]
    viscous_nm_s_rad: tuple[float, float]
    load_loss: tuple[float, float]  # 1 - efficiency
    sign_scale_rad_s: tuple[float, float]

    @classmethod
    def from_device(cls, device: DeviceSpec,
                    velocity_window_s: float = DRIVE_VELOCITY_WINDOW_S) -> JointFriction:
        if not velocity_window_s > 0.0:
            raise ValueError(f"velocity_window_s must be > 0, got {velocity_window_s}")
        joints = (device.joints.knee, device.joints.ankle)
        return cls(
            tuple(j.coulomb_friction_nm for j in joints),  # type: ignore[arg-type]
            tuple(j.viscous_friction_nm_s_rad for j in joints),  # type: ignore[arg-type]
            tuple(1.0 - j.efficiency for j in joints),  # type: ignore[arg-type]
            tuple(2.0 * math.pi / (j.encoder_counts_per_rev * j.gear_ratio) / velocity_window_s
                  for j in joints))  # type: ignore[arg-type]

    def resistance(self, qd_knee: float, qd_ankle: float, u_knee: float,
                   u_ankle: float) -> tuple[float, float]:
        """(knee, ankle) friction torque opposing the motion, as a term of H [N m]."""
        (ck, ca), (bk, ba) = self.coulomb_nm, self.viscous_nm_s_rad
        (lk, la), (sk, sa) = self.load_loss, self.sign_scale_rad_s
        knee = bk * qd_knee + (ck + lk * abs(u_knee)) * math.tanh(qd_knee / sk)
        ankle = ba * qd_ankle + (ca + la * abs(u_ankle)) * math.tanh(qd_ankle / sa)
        return knee, ankle

    def add_to(self, h: FloatArray, qd: FloatArray, u_knee: float, u_ankle: float) -> tuple[float, float]:
        """Add the resistance at the velocities ``qd`` to the model's ``h`` in place; returns it."""
        fk, fa = self.resistance(qd.item(KNEE_INDEX), qd.item(ANKLE_INDEX), u_knee, u_ankle)
        h[KNEE_INDEX] += fk
        h[ANKLE_INDEX] += fa
        return fk, fa
