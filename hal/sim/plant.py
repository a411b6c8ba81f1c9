"""The plant: the planar prosthesis in Pinocchio, stepped by semi-implicit
Euler with ABA forward dynamics.

- Parameters are perturbed from the controller's device file by a seeded
  relative amount (:func:`perturb_device`), so no controller has the true model.
- Reflected rotor inertia (rotor x ratio^2) is the joints' armature.
- Joint friction (viscous + tanh-smoothed Coulomb) and the joint stops (stiff
  spring-dampers) are integrated linearly-implicitly: their derivative enters
  the armature for the step (they act on one coordinate each, so this is exact
  for the linear part), which keeps them stable at any plant rate.
- Motor torque is clipped at the drive's peak output torque.
- Ground contact is per insole cell (:mod:`hal.sim.contact`), applied to the
  foot as an external wrench; the human's socket wrench enters the three base
  coordinates directly (prismatic x, z and pitch act at the socket origin).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from framework.config.device import DeviceSpec
from framework.config.sim import PlantConfig
from framework.insole import insole_layout
from framework.model import ANKLE_INDEX, KNEE_INDEX, armature, build_pinocchio_model
from framework.signals import FloatArray
from hal.sim.contact import FootContact
from hal.sim.terrain import ContactLaw, GroundProfile, TerrainSpec

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
JOINT_INDEX = {"knee": KNEE_INDEX, "ankle": ANKLE_INDEX}


def perturb_device(device: DeviceSpec, relative: float, rng: np.random.Generator) -> DeviceSpec:
    """A copy of ``device`` with masses, COMs, inertias, rotor inertia and
    friction each scaled by an independent uniform factor in [1 - r, 1 + r]
    (COMs shifted by r x link length). Geometry and limits stay: they are
    measured, not estimated."""
    if relative <= 0.0:
        return device
    data: dict[str, Any] = device.model_dump()

    def factor() -> float:
        return 1.0 + relative * float(rng.uniform(-1.0, 1.0))

    for link in data["links"].values():
        link["mass_kg"] *= factor()
        link["inertia_kgm2"] *= factor()
        scale = max(link["length_m"], 0.05)
        link["com_m"] = [c + relative * scale * float(rng.uniform(-1.0, 1.0)) for c in link["com_m"]]
    for joint in data["joints"].values():
        joint["rotor_inertia_kgm2"] *= factor()
        joint["coulomb_friction_nm"] *= factor()
        joint["viscous_friction_nm_s_rad"] *= factor()
    return DeviceSpec.model_validate(data)


@dataclass(frozen=True)
class JointPhysics:
    index: int
    torque_limit_nm: float
    coulomb_nm: float
    viscous_nm_s_rad: float
    reflected_kgm2: float
    q_min: float
    q_max: float


class Plant:
    """State ``q``, ``qd`` (SUBSYSTEM_COORDINATES order), ``qdd`` of the last step."""

    def __init__(self, device: DeviceSpec, terrain: TerrainSpec, ground: GroundProfile,
                 config: PlantConfig) -> None:
        self.device = device
        self.config = config
        self.model, self.frames = build_pinocchio_model(device)
        self.data = self.model.createData()
        self.armature_base = armature(device)
        self.model.armature = self.armature_base.copy()
        self._arm = self.model.armature  # writable view into the model
        self.joints = {name: self._joint_physics(name) for name in JOINT_INDEX}
        self.ankle_joint = self.model.getJointId("ankle")
        self.q = np.zeros(self.model.nq)
        self.qd = np.zeros(self.model.nv)
        self.qdd = np.zeros(self.model.nv)
        self.tau = np.zeros(self.model.nv)
        self.command_nm = {name: 0.0 for name in JOINT_INDEX}
        self.applied_nm = {name: 0.0 for name in JOINT_INDEX}
        self.socket_wrench = np.zeros(3)
        self.fext = pin.StdVec_Force()
        for _ in range(self.model.njoints):
            self.fext.append(pin.Force.Zero())
        self.mass_kg = float(sum(inertia.mass for inertia in self.model.inertias))
        layout = insole_layout(device.foot.insole)
        law = ContactLaw.from_spec(terrain)
        self.contact = FootContact(layout, device.foot.ankle_height_m, law, ground,
                                   terrain.bristle_ratio, self.mass_kg / layout.n_cells,
                                   config.bristle_damping_ratio, config.contact_damping)
        self.law = law

    def _joint_physics(self, name: str) -> JointPhysics:
        spec = getattr(self.device.joints, name)
        friction = self.config.joint_friction
        return JointPhysics(JOINT_INDEX[name], spec.torque_limit_nm,
                            spec.coulomb_friction_nm if friction else 0.0,
                            spec.viscous_friction_nm_s_rad if friction else 0.0,
                            spec.reflected_inertia_kgm2, spec.position_min_rad, spec.position_max_rad)

    # ------------------------------------------------------------------
    def set_state(self, q: FloatArray, qd: FloatArray) -> None:
        self.q[:] = q
        self.qd[:] = qd
        self.foot_pose()
        pose = self.foot_pose()
        self.contact.reset_anchors(pose[0], pose[1], pose[2])

    def set_command(self, name: str, torque_nm: float) -> None:
        if name not in self.command_nm:
            raise KeyError(f"unknown joint '{name}' (known: {sorted(self.command_nm)})")
        self.command_nm[name] = float(torque_nm)

    def foot_pose(self) -> tuple[float, float, float]:
        """(x, z, pitch) of the ankle joint frame in the world, at the current q."""
        pin.forwardKinematics(self.model, self.data, self.q)
        placement = self.data.oMi[self.ankle_joint]
        r = placement.rotation
        t = placement.translation
        return float(t[0]), float(t[2]), float(math.atan2(r[0, 2], r[0, 0]))

    def step(self, dt: float) -> None:
        """One semi-implicit Euler step of ``dt`` seconds."""
        model, data, q, qd, tau = self.model, self.data, self.q, self.qd, self.tau
        pin.forwardKinematics(model, data, q, qd)
        placement = data.oMi[self.ankle_joint]
        rot = placement.rotation
        pos = placement.translation
        vel = pin.getVelocity(model, data, self.ankle_joint, _LWA)
        lin = vel.linear
        contact = self.contact
        contact.compute(float(pos[0]), float(pos[2]), math.atan2(rot[0, 2], rot[0, 0]),
                        float(lin[0]), float(lin[2]), float(vel.angular[1]))
        # The contact wrench in world axes about the ankle origin, to the joint frame.
        f_world = np.array([contact.fx, 0.0, contact.fz])
        m_world = np.array([0.0, contact.my, 0.0])
        self.fext[self.ankle_joint] = pin.Force(rot.T @ f_world, rot.T @ m_world)
        tau[0:3] = self.socket_wrench
        arm = self._arm
        for name, joint in self.joints.items():
            i = joint.index
            applied = min(max(self.command_nm[name], -joint.torque_limit_nm), joint.torque_limit_nm)
            self.applied_nm[name] = applied
            extra_torque, extra_damping = self._joint_passive(joint, float(q[i]), float(qd[i]), dt)
            tau[i] = applied + extra_torque
            arm[i] = joint.reflected_kgm2 + dt * extra_damping
        self.qdd[:] = pin.aba(model, data, q, qd, tau, self.fext)
        qd += dt * self.qdd
        q += dt * qd

    def _joint_passive(self, joint: JointPhysics, q: float, qd: float, dt: float) -> tuple[float, float]:
        """(torque, d(-torque)/d(qd) incl. dt x stiffness) of friction and stops."""
        torque = 0.0
        damping = 0.0
        if joint.coulomb_nm > 0.0 or joint.viscous_nm_s_rad > 0.0:
            vs = self.config.coulomb_velocity_scale_rad_s
            th = math.tanh(qd / vs)
            torque -= joint.viscous_nm_s_rad * qd + joint.coulomb_nm * th
            damping += joint.viscous_nm_s_rad + joint.coulomb_nm / vs * (1.0 - th * th)
        k, b = self.config.stop_stiffness_nm_rad, self.config.stop_damping_nm_s_rad
        if q < joint.q_min:
            torque += max(0.0, k * (joint.q_min - q) - b * qd)
            damping += b + k * dt
        elif q > joint.q_max:
            torque += min(0.0, k * (joint.q_max - q) - b * qd)
            damping += b + k * dt
        return torque, damping

    # ------------------------------------------------------------------
    def frame_pose(self, frame_id: int) -> tuple[float, float, float]:
        """(x, z, pitch) of a model frame at the current q (runs kinematics)."""
        pin.framesForwardKinematics(self.model, self.data, self.q)
        placement = self.data.oMf[frame_id]
        r = placement.rotation
        t = placement.translation
        return float(t[0]), float(t[2]), float(math.atan2(r[0, 2], r[0, 0]))

    def mechanical_energy(self) -> float:
        """Kinetic (with the reflected rotor inertia) plus gravitational energy, J."""
        self._arm[:] = self.armature_base
        mass = pin.crba(self.model, self.data, self.q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        kinetic = 0.5 * float(self.qd @ mass @ self.qd)
        potential = float(pin.computePotentialEnergy(self.model, self.data, self.q))
        return kinetic + potential

    def ground_truth(self) -> tuple[float, float, float]:
        """(fx, fz, my) of the ground on the foot at the ankle axis, world axes,
        ``my`` about +y (physical sign)."""
        c = self.contact
        return c.fx, c.fz, c.my
