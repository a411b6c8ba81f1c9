"""The controller contract (plugins implement it; the loop calls it).

Lifecycle, in the order the framework calls it::

    ctrl = Cls(Cls.Config.model_validate(params), slot="knee")   # at load, off the loop
    ctrl.configure(context)                                         # at load, off the loop
    ctrl.activate(state)          # between ticks, from the measured state (bumpless)
    out = ctrl.update(inputs)     # once per tick, must not block or allocate much
    ctrl.deactivate()             # between ticks, when swapped out or at stop

``update`` returns a :class:`ControllerOutput`; raising, or returning a
non-finite torque or ``ok=False``, makes the manager use the slot's fallback
within the same tick. Controllers keep no global state.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Generic, TypeVar

from framework.config.base import StrictModel
from framework.config.device import DeviceSpec
from framework.config.estimation import EstimationConfig
from framework.config.subject import SubjectSpec
from framework.limits import JointLimits
from framework.signals import ControllerOutput, EstimatedState, SensorFrame, _fast_new, _maker

#: Input names a controller may declare in ``needs``.
INPUT_KINDS: frozenset[str] = frozenset({"joints", "load_cell", "insole", "imu"})


class EmptyConfig(StrictModel):
    pass


ConfigT = TypeVar("ConfigT", bound=StrictModel)


@dataclass(frozen=True, slots=True)
class ControllerContext:
    """What a controller gets at ``configure``: static facts of the run."""

    slot: str
    rate_hz: float
    device: DeviceSpec
    subject: SubjectSpec
    gait_file: str | None = None
    base_dir: str = ""
    #: the run's estimator settings (window lengths the controller should match)
    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    #: per joint, the limits the safety layer enforces (framework/limits.py): plan within them
    #: (torque box, slew from ``ControlInputs.applied_nm``) and the safety layer never acts
    limits: Mapping[str, JointLimits] = field(default_factory=dict)


@_fast_new  # built once per slot per tick: the class call as cheap as the maker (1.2 -> 0.5 us)
@dataclass(frozen=True, slots=True)
class ControlInputs:
    """Per-tick inputs. ``known_torques_nm`` holds torques already decided this
    tick by slots earlier in the order (the ankle's torque, for the knee QP);
    ``applied_nm`` the torques the safety layer wrote last tick (read only; empty when
    unknown), from which the slew window of ``ControllerContext.limits`` is measured."""

    t_s: float
    dt_s: float
    state: EstimatedState
    sensors: SensorFrame
    known_torques_nm: dict[str, float]
    applied_nm: Mapping[str, float] = field(default_factory=dict)


#: ControlInputs without the class call (the manager's per-slot inputs; framework/signals._maker)
make_control_inputs: Callable[..., ControlInputs] = _maker(ControlInputs)


class Controller(ABC, Generic[ConfigT]):
    """Base class of every controller plugin, generic over its parameters' model:
    ``class MyPD(Controller[MyPDConfig])`` with ``Config = MyPDConfig`` gives a
    ``self.config`` typed as ``MyPDConfig`` (checked at construction)."""

    #: pydantic model of this controller's parameters (``extra="forbid"``).
    Config: ClassVar[type[StrictModel]] = EmptyConfig
    #: sensor inputs the controller relies on; stale or faulted ones trigger the fallback.
    needs: ClassVar[frozenset[str]] = frozenset({"joints"})
    #: True for a controller built to command other slots' joints too (knee_ankle_id_clf_qp):
    #: those slots then stand by and step in when it falls back. Otherwise such a claim is
    #: an error at load (two controllers may not command the same joint).
    takes_over_slots: ClassVar[bool] = False

    def __init__(self, config: ConfigT, slot: str) -> None:
        if not isinstance(config, self.Config):
            raise TypeError(f"{type(self).__name__} expects {self.Config.__name__}, got {type(config).__name__}")
        unknown = self.needs - INPUT_KINDS
        if unknown:
            raise ValueError(f"{type(self).__name__}.needs has unknown inputs {sorted(unknown)}")
        self.config: ConfigT = config
        self.slot = slot

    @classmethod
    def from_params(cls, params: dict[str, Any], slot: str) -> Controller[Any]:
        config: Any = cls.Config.model_validate(params)  # an instance of the subclass's ConfigT
        return cls(config, slot)

    def commanded_joints(self) -> tuple[str, ...]:
        """Joints this controller commands exclusively; by default its slot's joint."""
        return (self.slot,)

    def configure(self, context: ControllerContext) -> None:
        """Build models and preallocate; runs off the loop."""

    def activate(self, state: EstimatedState) -> None:
        """Start from the measured state (bumpless); runs between ticks."""

    @abstractmethod
    def update(self, inputs: ControlInputs) -> ControllerOutput:
        """Decide this tick's torques."""

    def deactivate(self) -> None:
        """Release what activate took; runs between ticks."""
