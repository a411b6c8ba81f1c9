"""Device file schema (``configs/devices/*.yaml``): the prosthesis' geometry,
inertia, drive train and sensor mounting.

Frames (all planar, x forward, z up, at zero joint angles: leg straight, foot flat):
- ``socket`` link: origin at the socket / load-cell interface (floating base);
  the knee axis sits at ``(0, -links.socket.length_m)``.
- ``shank`` link: origin at the knee axis; the ankle axis at ``(0, -links.shank.length_m)``.
- ``foot`` link: origin at the ankle axis; the sole plane at ``z = -foot.ankle_height_m``.
COM positions are given in their link frame; inertias about the COM and the pitch axis.
"""

from __future__ import annotations

from pydantic import Field, model_validator

from framework.config.base import StrictModel


class LinkSpec(StrictModel):
    length_m: float = Field(ge=0.0)
    mass_kg: float = Field(gt=0.0)
    com_m: tuple[float, float] = Field(description="(x, z) of the COM in the link frame")
    inertia_kgm2: float = Field(gt=0.0, description="pitch inertia about the COM")


class JointSpec(StrictModel):
    gear_ratio: float = Field(gt=0.0, description="motor turns per output turn")
    motor_peak_torque_nm: float = Field(gt=0.0)
    efficiency: float = Field(0.8, gt=0.0, le=1.0, description="drive-train efficiency [verify]")
    rotor_inertia_kgm2: float = Field(ge=0.0, description="motor-side rotor inertia [verify]")
    coulomb_friction_nm: float = Field(0.0, ge=0.0, description="output side [verify]")
    viscous_friction_nm_s_rad: float = Field(0.0, ge=0.0, description="output side [verify]")
    position_min_rad: float
    position_max_rad: float
    velocity_max_rad_s: float = Field(gt=0.0)
    rated_torque_mnm: float = Field(gt=0.0, description="drive object 0x6076, motor side, mN m")
    encoder_counts_per_rev: int = Field(gt=0, description="motor-side counts per revolution")

    @property
    def torque_limit_nm(self) -> float:
        """Peak output torque: motor peak through the gear and its efficiency."""
        return self.motor_peak_torque_nm * self.gear_ratio * self.efficiency

    @property
    def reflected_inertia_kgm2(self) -> float:
        return self.rotor_inertia_kgm2 * self.gear_ratio**2

    @model_validator(mode="after")
    def _limits_ordered(self) -> JointSpec:
        if self.position_min_rad >= self.position_max_rad:
            raise ValueError("position_min_rad must be below position_max_rad")
        return self


class InsoleGeometry(StrictModel):
    """Cell grid of the insole; the outline is a heel / arch / ball profile."""

    cell_pitch_m: float = Field(0.0128, gt=0.0)
    length_m: float = Field(0.26, gt=0.0)
    heel_width_m: float = Field(0.064, gt=0.0)
    arch_width_m: float = Field(0.055, gt=0.0)
    ball_width_m: float = Field(0.096, gt=0.0)
    heel_x_m: float = Field(-0.06, description="rear edge of the insole relative to the ankle axis")
    full_scale_kpa: float = Field(206.8, gt=0.0)
    expected_cells: int = Field(101, gt=0)


class FootSpec(StrictModel):
    ankle_height_m: float = Field(gt=0.0, description="ankle axis above the sole")
    heel_x_m: float = Field(description="heel contact point, x relative to the ankle")
    toe_x_m: float = Field(description="toe contact point, x relative to the ankle")
    insole: InsoleGeometry = Field(default_factory=InsoleGeometry)


class MountSpec(StrictModel):
    link: str = "socket"
    x_m: float = 0.0
    z_m: float = 0.0
    pitch_rad: float = 0.0


class DeviceLinks(StrictModel):
    socket: LinkSpec
    shank: LinkSpec
    foot: LinkSpec


class DeviceJoints(StrictModel):
    knee: JointSpec
    ankle: JointSpec


class DeviceSpec(StrictModel):
    name: str
    description: str = ""
    links: DeviceLinks
    joints: DeviceJoints
    foot: FootSpec
    load_cell: MountSpec = Field(default_factory=MountSpec)
    imu: MountSpec = Field(default_factory=MountSpec)

    @property
    def total_mass_kg(self) -> float:
        links = self.links
        return links.socket.mass_kg + links.shank.mass_kg + links.foot.mass_kg
