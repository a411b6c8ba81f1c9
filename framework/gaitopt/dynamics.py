"""Symbolic dynamics of the planar biped (CasADi SX) and the same biped as a Pinocchio model.

``D(q) qdd + H(q, qd) = B u + J_c(q)^T lambda`` with ``q`` as :data:`body.COORDINATES`,
``u`` the six joint torques (in the sense of their coordinates), ``lambda`` the ground wrench
``(fx, fz, my)`` on a stance foot at its sole point, world axes, moment about +y (the
conventions of ``docs/conventions.md``). ``H = C qd + G`` is built from the Lagrangian:
``C qd = (dD/dq qd) qd - 1/2 d(qd^T D qd)/dq``, ``G = dV/dq``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import pinocchio as pin

from framework.gaitopt.body import NQ, PlanarTree
from framework.model import GRAVITY_M_S2

SIDES: tuple[str, ...] = ("human", "prosthesis")


def _rot(phi: ca.SX, p: tuple[float, float]) -> tuple[ca.SX, ca.SX]:
    c, s = ca.cos(phi), ca.sin(phi)
    return c * p[0] + s * p[1], -s * p[0] + c * p[1]


@dataclass
class BipedDynamics:
    """CasADi functions of the biped (all SX, numeric or symbolic arguments)."""

    tree: PlanarTree
    mass_matrix: ca.Function        # q -> D (9x9)
    bias: ca.Function               # q, qd -> H (9)
    contact: dict[str, ca.Function]  # side: q, qd -> h (3), J (3x9), Jdot qd (3)
    points: ca.Function             # q -> 2 x n_frames positions (frame order of tree.frames)
    point_velocities: ca.Function   # q, qd -> 2 x n_frames
    com: ca.Function                # q -> (x, z) of the whole-body COM
    kinetic: ca.Function            # q, qd -> T
    potential: ca.Function          # q -> V

    @property
    def frame_names(self) -> list[str]:
        return [f.name for f in self.tree.frames]


def build_dynamics(tree: PlanarTree, gravity: float = GRAVITY_M_S2) -> BipedDynamics:
    q = ca.SX.sym("q", NQ)
    qd = ca.SX.sym("qd", NQ)
    pos: list[tuple[ca.SX, ca.SX]] = [(q[0], q[1])]
    phi: list[ca.SX] = [q[2]]
    for i, joint in enumerate(tree.joints):
        px, pz = pos[joint.parent]
        ox, oz = _rot(phi[joint.parent], joint.origin_m)
        pos.append((px + ox, pz + oz))
        phi.append(phi[joint.parent] + joint.axis_sign * q[3 + i])

    def point(j: int, p: tuple[float, float]) -> ca.SX:
        ox, oz = _rot(phi[j], p)
        return ca.vertcat(pos[j][0] + ox, pos[j][1] + oz)

    d = ca.SX.zeros(NQ, NQ)
    v = ca.SX(0.0)
    mass = 0.0
    com = ca.SX.zeros(2)
    for j, body in tree.bodies:
        c = point(j, body.com_m)
        jp = ca.jacobian(c, q)
        jphi = ca.jacobian(phi[j], q)
        d += body.mass_kg * (jp.T @ jp) + body.inertia_kgm2 * (jphi.T @ jphi)
        v += body.mass_kg * gravity * c[1]
        mass += body.mass_kg
        com += body.mass_kg * c
    d = 0.5 * (d + d.T)
    for i, joint in enumerate(tree.joints):
        if joint.armature_kgm2:
            d[3 + i, 3 + i] += joint.armature_kgm2
    t = 0.5 * ca.dot(qd, d @ qd)
    h = ca.jacobian(d @ qd, q) @ qd - ca.gradient(t, q) + ca.gradient(v, q)
    contact: dict[str, ca.Function] = {}
    for side in SIDES:
        f = tree.frame(f"{side}_sole")
        hc = ca.vertcat(point(f.joint, f.point_m), phi[f.joint])
        jc = ca.jacobian(hc, q)
        jdqd = ca.jacobian(jc @ qd, q) @ qd
        contact[side] = ca.Function(f"contact_{side}", [q, qd], [hc, jc, jdqd],
                                    ["q", "qd"], ["h", "J", "Jdot_qd"])
    pts = ca.horzcat(*[point(f.joint, f.point_m) for f in tree.frames])
    vel = ca.jacobian(ca.vec(pts), q) @ qd
    return BipedDynamics(
        tree=tree,
        mass_matrix=ca.Function("D", [q], [d]),
        bias=ca.Function("H", [q, qd], [h]),
        contact=contact,
        points=ca.Function("points", [q], [pts]),
        point_velocities=ca.Function("point_velocities", [q, qd], [ca.reshape(vel, 2, len(tree.frames))]),
        com=ca.Function("com", [q], [com / mass]),
        kinetic=ca.Function("T", [q, qd], [t]),
        potential=ca.Function("V", [q], [v]),
    )


def actuation_matrix() -> np.ndarray:
    """B (9x6): each joint torque acts on its own coordinate; the base is unactuated."""
    b = np.zeros((NQ, NQ - 3))
    b[3:, :] = np.eye(NQ - 3)
    return b


# --------------------------------------------------------------------------- Pinocchio twin

def pinocchio_tree(tree: PlanarTree, name: str, gravity: float = GRAVITY_M_S2) -> tuple[pin.Model, list[int]]:
    """A planar tree as a pin.Model (as framework/model.py builds the device): base x, z,
    pitch about +y at the hip joint centre, revolute joints about +-y, each body's pitch
    inertia on all three axes (planar motion sees only yy), and the tree's frames. Returns
    the model and the Pinocchio joint id of each tree joint (0: the torso pitch)."""
    model = pin.Model()
    model.name = name
    model.gravity = pin.Motion(np.array([0.0, 0.0, -gravity, 0.0, 0.0, 0.0]))
    ident = pin.SE3.Identity()
    jx = model.addJoint(0, pin.JointModelPX(), ident, "base_x")
    jz = model.addJoint(jx, pin.JointModelPZ(), ident, "base_z")
    ids = [model.addJoint(jz, pin.JointModelRY(), ident, "torso_pitch")]
    for joint in tree.joints:
        axis = pin.JointModelRY() if joint.axis_sign > 0 else \
            pin.JointModelRevoluteUnaligned(np.array([0.0, -1.0, 0.0]))
        placement = pin.SE3(np.eye(3), np.array([joint.origin_m[0], 0.0, joint.origin_m[1]]))
        ids.append(model.addJoint(ids[joint.parent], axis, placement, joint.name))
    armature = np.zeros(model.nv)
    for k, joint in enumerate(tree.joints):
        armature[model.joints[ids[k + 1]].idx_v] = joint.armature_kgm2
    model.armature = armature  # crba and rnea add it to D's diagonal
    for j, body in tree.bodies:
        i = body.inertia_kgm2
        inertia = pin.Inertia(body.mass_kg, np.array([body.com_m[0], 0.0, body.com_m[1]]), np.diag([i, i, i]))
        model.appendBodyToJoint(ids[j], inertia, ident)
    for f in tree.frames:
        placement = pin.SE3(np.eye(3), np.array([f.point_m[0], 0.0, f.point_m[1]]))
        model.addFrame(pin.Frame(f.name, ids[f.joint], placement, pin.FrameType.OP_FRAME))
    return model, ids


def build_pinocchio_biped(tree: PlanarTree, gravity: float = GRAVITY_M_S2) -> pin.Model:
    """The whole biped tree as a pin.Model (:func:`pinocchio_tree`)."""
    model, _ = pinocchio_tree(tree, "amputee_prosthesis_biped", gravity)
    if model.nq != NQ or model.nv != NQ:
        raise AssertionError(f"biped model has nq={model.nq}; expected {NQ}")
    return model
