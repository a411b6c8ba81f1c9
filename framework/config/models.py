"""The whole run config: one YAML file chooses device, subject, HAL, controllers,
gait, scheduler, simulation, dashboard and recording."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from framework.config.base import PluginSpec, StrictModel
from framework.config.dashboard import DashboardConfig
from framework.config.device import DeviceSpec
from framework.config.estimation import EstimationConfig
from framework.config.recording import RecordingConfig, TrialMeta
from framework.config.sim import SimConfig
from framework.config.subject import SubjectSpec


class ControllerSlot(StrictModel):
    """One controller slot (``knee``, ``ankle``): the active controller, its
    fallback, and the alternatives a clinician may swap to at run time."""

    type: str = Field(min_length=1)
    params: dict[str, object] = Field(default_factory=dict)
    fallback: PluginSpec | None = Field(
        default_factory=lambda: PluginSpec(type="zero_torque"),
        description="takes over within the same tick on exception, non-finite output or stale input",
    )
    alternatives: list[PluginSpec] = Field(default_factory=list)

    @property
    def spec(self) -> PluginSpec:
        return PluginSpec(type=self.type, params=dict(self.params))

    def candidates(self) -> list[PluginSpec]:
        """The active spec first, then every other configured alternative (so that
        ``--set controllers.knee.type=<an alternative>`` just promotes it)."""
        specs = [self.spec]
        for alt in self.alternatives:
            if alt.type not in {s.type for s in specs}:
                specs.append(alt)
        return specs


class ControllersConfig(StrictModel):
    slots: dict[str, ControllerSlot] = Field(default_factory=dict)
    order: list[str] = Field(default_factory=lambda: ["ankle", "knee"],
                             description="update order; earlier torques are known to later slots")
    swap_ramp_s: float = Field(0.1, ge=0.0, le=2.0, description="torque blend time on a swap")

    @model_validator(mode="before")
    @classmethod
    def _slots_inline(cls, data: object) -> object:
        # Let YAML say `controllers: {knee: {...}, ankle: {...}}` directly.
        if isinstance(data, dict) and "slots" not in data:
            reserved = {"order", "swap_ramp_s"}
            slots = {k: v for k, v in data.items() if k not in reserved}
            rest = {k: v for k, v in data.items() if k in reserved}
            return {"slots": slots, **rest}
        return data

    @model_validator(mode="after")
    def _order_matches_slots(self) -> ControllersConfig:
        # a given order must name slots, once each: a typo ("ankel") used to be dropped and its
        # slot appended last, so the knee ran without the ankle's torque; a name twice ran
        # that controller twice a tick. The default order may name slots this run lacks.
        if "order" in self.model_fields_set:
            unknown = [s for s in self.order if s not in self.slots]
            twice = sorted({s for s in self.order if self.order.count(s) > 1})
            if unknown or twice:
                problem = (f"{', '.join(repr(s) for s in unknown)} not a configured slot" if unknown
                           else f"{', '.join(repr(s) for s in twice)} given more than once")
                raise ValueError(f"order: {problem} (slots: {', '.join(self.slots) or 'none'})")
        order = [s for s in self.order if s in self.slots]
        missing = [s for s in self.slots if s not in order]
        object.__setattr__(self, "order", order + missing)
        return self


class RealtimeSettings(StrictModel):
    priority: int | None = Field(None, ge=1, le=99, description="SCHED_FIFO priority")
    cpu_affinity: list[int] | None = None
    mlockall: bool = False
    gc_freeze: bool = True


class SchedulerConfig(StrictModel):
    rate_hz: float = Field(166.0, ge=10.0, le=5000.0)
    realtime: bool | None = Field(
        None, description="pace by the wall clock; default: true unless hal.mode is sim without dashboard")
    overrun_policy: Literal["count", "skip", "stop"] = "count"
    max_consecutive_overruns: int = Field(50, ge=1, description="with policy 'stop'")
    max_consecutive_stage_failures: int = Field(
        25, ge=1, le=10000,
        description="ticks in a row with a failing stage (read, estimate, ...) before a controlled stop")
    spin_us: float = Field(150.0, ge=0.0, le=5000.0, description="busy-wait tail before each deadline")
    rt: RealtimeSettings = Field(default_factory=RealtimeSettings)


class StaleAfter(StrictModel):
    """Age (s) beyond which a sample of each input counts as stale."""

    joints: float = Field(0.02, gt=0.0, le=1.0)
    load_cell: float = Field(0.02, gt=0.0, le=1.0)
    insole: float = Field(0.015, gt=0.0, le=1.0)
    imu: float = Field(0.02, gt=0.0, le=1.0)

    def get(self, name: str, default: float = 0.02) -> float:
        """By input name (``joints``, ``load_cell``, ``insole``, ``imu``)."""
        value = getattr(self, name, None)
        return float(value) if isinstance(value, float) else default

    def __getitem__(self, name: str) -> float:
        if name not in type(self).model_fields:
            raise KeyError(name)
        return float(getattr(self, name))

    def items(self) -> list[tuple[str, float]]:
        return [(name, float(getattr(self, name))) for name in type(self).model_fields]


class HalConfig(StrictModel):
    mode: str = Field("sim", pattern=r"^[a-z][a-z0-9_]{0,63}$",
                      description="a prosthesis.hal_modes entry point: sim, emulated, hardware, "
                                  "standin, or a lab's own")
    devices: dict[str, PluginSpec] = Field(default_factory=dict)
    stale_after_s: StaleAfter = Field(default_factory=StaleAfter,
                                      description="age beyond which a device's sample counts as stale")
    faults: dict[str, object] = Field(
        default_factory=dict, description="emulated mode: fault plan {seed, faults: [...]} (hal.faults.FaultPlanConfig)")


class SafetyConfig(StrictModel):
    torque_rate_limit_nm_s: float | None = Field(
        None, gt=0.0, le=1e5,
        description="torque slew limit per joint; default: the joint's peak torque over torque_rise_time_s")
    torque_rise_time_s: float = Field(
        0.05, gt=0.0, le=1.0,
        description="zero to peak torque at the default slew limit (50 ms: the order of a fast "
                    "reflex, so a jump the wearer did not expect can still be met) [verify]")
    restart_ramp_s: float = Field(
        0.5, ge=0.0, le=5.0,
        description="after an e-stop reset, a fallback switch or drives coming back, the torque "
                    "limit ramps from zero to full over this time")
    estop_mode: Literal["zero_torque", "damping"] = "damping"
    estop_damping_nm_s_rad: float = Field(3.0, ge=0.0, le=50.0)
    joint_limit_margin_rad: float = Field(0.03, ge=0.0, le=0.5)
    joint_limit_stiffness_nm_rad: float = Field(300.0, ge=0.0, le=1e4)
    torque_limit_scale: float = Field(1.0, gt=0.0, le=1.0, description="fraction of the device peak torque")


class TelemetryConfig(StrictModel):
    name: str = Field("prosthesis", pattern=r"^[A-Za-z0-9_.-]{1,40}$")
    capacity: int = Field(65536, ge=64, le=1 << 22)


class RunConfig(StrictModel):
    device: DeviceSpec
    subject: SubjectSpec
    hal: HalConfig = Field(default_factory=HalConfig)
    controllers: ControllersConfig
    gait: str | None = Field(None, description="gait library file (configs/gaits/...)")
    estimation: EstimationConfig = Field(default_factory=EstimationConfig)
    scheduler: SchedulerConfig = Field(default_factory=SchedulerConfig)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    sim: SimConfig = Field(default_factory=SimConfig)
    dashboard: DashboardConfig = Field(default_factory=DashboardConfig)
    recording: RecordingConfig = Field(default_factory=RecordingConfig)
    telemetry: TelemetryConfig = Field(default_factory=TelemetryConfig)
    trial: TrialMeta = Field(default_factory=TrialMeta)
    duration_s: float | None = Field(None, gt=0.0, description="stop after this long (loop clock)")
    source_file: str = Field("", description="set by the loader")
    data_files: dict[str, dict[str, str]] = Field(
        default_factory=dict, description="set by the loader: resolved path and sha256 of each referenced data file")
    base_dir: str = Field("", description="set by the loader: directory for relative references")

    @model_validator(mode="after")
    def _limits_stay_meaningful(self) -> RunConfig:
        margin = self.safety.joint_limit_margin_rad
        for name in ("knee", "ankle"):
            joint = getattr(self.device.joints, name)
            room = (joint.position_max_rad - margin) - (joint.position_min_rad + margin)
            if room < 0.1:
                raise ValueError(
                    f"safety.joint_limit_margin_rad={margin} leaves the {name} only {room:.3f} rad between "
                    f"its soft limits ({joint.position_min_rad} .. {joint.position_max_rad} rad in the "
                    f"device file): at least 0.1 rad must remain")
        return self

    @property
    def paced_realtime(self) -> bool:
        if self.scheduler.realtime is not None:
            return self.scheduler.realtime
        return self.hal.mode != "sim" or self.dashboard.enabled
