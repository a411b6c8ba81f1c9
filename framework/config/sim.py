"""``sim:`` section: the simulated world (owned by ``hal/sim``).

Numbers marked [verify] in shared REFERENCE_DATA.md are defaults here, never
hard-coded in the simulator, so a better source changes a YAML value only.
"""

from __future__ import annotations

from pydantic import Field, model_validator

from framework.config.base import PluginSpec, StrictModel


class EncoderModelConfig(StrictModel):
    """Incremental motor-side encoder read by the drive (REFERENCE_DATA section 4)."""

    velocity_window_s: float = Field(0.001, gt=0.0, le=0.05,
                                     description="drive velocity = position difference over this window")
    torque_noise_nm: float = Field(0.05, ge=0.0, description="white noise on the drive's torque reading")
    delay_s: float = Field(0.0, ge=0.0, le=0.05)


class LoadCellModelConfig(StrictModel):
    """SRI M3564F: y = sat((I + X) w + b(t) + n), one sample per control tick."""

    full_scale: tuple[float, float, float, float, float, float] = (2500.0, 2500.0, 5000.0,
                                                                   200.0, 200.0, 100.0)
    crosstalk_fs: float = Field(0.01, ge=0.0, le=0.2, description="|X_ij| bound, fraction of FS")
    drift_fs_per_min: float = Field(0.001, ge=0.0, description="random-walk sd per sqrt(minute), fraction of FS")
    noise_fs: float = Field(0.0005, ge=0.0, description="white noise sd, fraction of FS")
    delay_s: float = Field(0.0, ge=0.0, le=0.05, description="sample age when the loop reads it")


class InsoleModelConfig(StrictModel):
    """Tactilus SP049 per-cell model (REFERENCE_DATA section 4)."""

    scan_rate_hz: float = Field(200.0, gt=0.0, le=2000.0)
    delay_s: float = Field(0.005, ge=0.0, le=0.1, description="scan to controller (paper: 5 ms)")
    gain_sd: float = Field(0.05, ge=0.0, le=0.5, description="fixed per-cell gain spread")
    step_gain_sd: float = Field(0.01, ge=0.0, le=0.5, description="per-cell gain redrawn every foot strike")
    hysteresis: float = Field(0.05, ge=0.0, le=0.5, description="play-operator width, fraction of recent peak")
    peak_memory_s: float = Field(1.0, gt=0.0, description="time constant of the 'recent peak'")
    noise_fs: float = Field(0.005, ge=0.0, description="white noise sd, fraction of full scale")
    bits: int = Field(10, ge=4, le=16, description="quantisation of 0..full scale")


class ImuModelConfig(StrictModel):
    """Yost 3-Space class MEMS IMU [verify]."""

    rate_hz: float = Field(750.0, gt=0.0, le=5000.0)
    delay_s: float = Field(0.0, ge=0.0, le=0.05)
    gyro_noise_deg_s_rthz: float = Field(0.02, ge=0.0)
    gyro_bias_instability_deg_h: float = Field(15.0, ge=0.0)
    accel_noise_ug_rthz: float = Field(150.0, ge=0.0)
    accel_bias_mg: float = Field(20.0, ge=0.0, description="turn-on bias bound per axis")
    orientation_noise_deg: float = Field(0.1, ge=0.0, description="onboard filter output noise")


class SensorModelsConfig(StrictModel):
    """Sensor models of the simulated devices; ``ideal: true`` turns every
    noise, bias and quantisation off (rates and delays stay)."""

    ideal: bool = False
    encoder: EncoderModelConfig = Field(default_factory=EncoderModelConfig)
    load_cell: LoadCellModelConfig = Field(default_factory=LoadCellModelConfig)
    insole: InsoleModelConfig = Field(default_factory=InsoleModelConfig)
    imu: ImuModelConfig = Field(default_factory=ImuModelConfig)


class PlantConfig(StrictModel):
    """Numerics and physics switches of the plant."""

    joint_friction: bool = True
    load_dependent_friction: bool = Field(True, description="gear losses (1 - efficiency) |tau| as Coulomb "
                                          "friction; the drive limit is then the motor peak through the gear")
    coulomb_velocity_scale_rad_s: float = Field(0.01, gt=0.0, description="tanh smoothing of Coulomb friction")
    stop_stiffness_nm_rad: float = Field(5000.0, ge=0.0, description="joint stops (spring part)")
    stop_damping_nm_s_rad: float = Field(40.0, ge=0.0)
    contact_damping: bool = True
    bristle_damping_ratio: float = Field(1.0, ge=0.0, description="of the per-cell bristle (1 = critical)")


class FallConfig(StrictModel):
    """What ends a trial as a fall."""

    socket_drop_m: float = Field(0.15, gt=0.0, description="socket below its nominal standing height by")
    knee_collapse_rad: float = Field(1.0, gt=0.0, description="knee flexion in stance beyond this")
    collapse_s: float = Field(0.25, ge=0.0, description="a drop or knee collapse is a fall once it lasts this "
                              "long: longer than a recovered stumble (corrective responses 0.1-0.2 s, "
                              "docs/decisions/sim.md) [verify]")
    contact_lost_s: float = Field(0.15, gt=0.0, description="no ground force in mid-stance for this long")
    contact_lost_n: float = Field(20.0, ge=0.0)


class SimConfig(StrictModel):
    terrain: str = Field("rubber_floor", description="terrain preset name or YAML path")
    seed: int = 0
    plant_rate_hz: float = Field(2000.0, ge=500.0, le=20000.0)
    model_perturbation: float = Field(0.03, ge=0.0, le=0.5,
                                      description="relative spread of plant parameters vs the model")
    human: PluginSpec = Field(default_factory=lambda: PluginSpec(type="scripted"))
    sensors: SensorModelsConfig = Field(default_factory=SensorModelsConfig)
    plant: PlantConfig = Field(default_factory=PlantConfig)
    fall: FallConfig = Field(default_factory=FallConfig)
    end_on_fall: bool = Field(True, description="emit the fall event (the loop ends the trial)")

    @model_validator(mode="after")
    def _rate_sane(self) -> SimConfig:
        if self.sensors.insole.scan_rate_hz > self.plant_rate_hz:
            raise ValueError("sensors.insole.scan_rate_hz cannot exceed plant_rate_hz")
        return self
