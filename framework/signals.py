"""Typed frames that cross module boundaries.

Every frame is a frozen, slotted dataclass. Units are carried in field names
(``_rad``, ``_n``, ``_nm``, ``_kpa``, ``_s``...). Every sensor sample carries a
:class:`SampleMeta` with its sample time, receive time, sequence number and
health, so the loop can check age and the safety layer can act on faults.

Planar conventions (sagittal plane, used everywhere): x forward, z up, y to
the subject's left. Pitch is rotation about +y (so a positive pitch moves a
hanging limb backward). Knee flexion positive, ankle dorsiflexion positive;
``docs/conventions.md`` has the details and sign of every quantity.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

_T = TypeVar("_T")
_NO_FACTORY_VALUE = object()  # "not passed" marker for a field with a default factory


def _fast_init(cls: type[_T]) -> type[_T]:
    """Give a frozen, slotted dataclass an ``__init__`` that sets its slots directly.

    Why: the generated ``__init__`` of a frozen dataclass sets every field through
    ``object.__setattr__(self, "name", value)`` (a global lookup, a name lookup in the
    type, then the slot's descriptor); calling each slot descriptor's ``__set__`` bound
    once is ~40 % cheaper (2.9 -> 1.9 us for ControllerOutput), and the controller and
    estimator build one frame each per tick. The class stays frozen and slotted (its
    ``__setattr__`` still raises), with the same parameters, defaults and default
    factories. The frames themselves now use :func:`_fast_new` (cheaper still); this one
    stays for classes outside this module (``framework.safety.InputStatus``).
    """
    if hasattr(cls, "__post_init__"):  # the generated __init__ would skip it
        raise TypeError(f"_fast_init cannot build {cls.__name__}: it has a __post_init__")
    fields = [f for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    params, body = [], []
    ns: dict[str, Any] = {"_NOF": _NO_FACTORY_VALUE}
    for f in fields:
        if not f.init or f.kw_only:
            raise TypeError(f"_fast_init does not handle field {cls.__name__}.{f.name} (init/kw_only)")
        ns[f"_s_{f.name}"] = getattr(cls, f.name).__set__  # the slot's member descriptor
        if f.default is not dataclasses.MISSING:
            ns[f"_d_{f.name}"] = f.default
            params.append(f"{f.name}=_d_{f.name}")
            body.append(f"    _s_{f.name}(self, {f.name})")
        elif f.default_factory is not dataclasses.MISSING:
            ns[f"_f_{f.name}"] = f.default_factory
            params.append(f"{f.name}=_NOF")
            body.append(f"    _s_{f.name}(self, _f_{f.name}() if {f.name} is _NOF else {f.name})")
        else:
            params.append(f.name)
            body.append(f"    _s_{f.name}(self, {f.name})")
    src = f"def __init__(self, {', '.join(params)}):\n" + ("\n".join(body) or "    pass") + "\n"
    exec(src, ns)  # the source is built above from the class's own field names
    init = ns["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__module__ = cls.__module__
    init.__annotations__ = dict(cls.__init__.__annotations__)
    cls.__init__ = init  # type: ignore[method-assign]
    return cls


_MAKER_NAMES = frozenset({"o", "_twin", "_cls", "_NOF", "_c", "self"})


def _check_swappable(cls: type, what: str) -> tuple[Any, ...]:
    """The fields of ``cls`` if a plain twin with its slots can become an instance of it
    (the makers' and :func:`_fast_new`'s condition), else a ``TypeError`` naming why."""
    fields = dataclasses.fields(cls)
    slots = tuple(getattr(cls, "__slots__", ()))
    if cls.__bases__ != (object,) or slots != tuple(f.name for f in fields):
        raise TypeError(f"{what} needs a slotted dataclass of object only: {cls.__name__}")
    if hasattr(cls, "__post_init__"):  # __init__ is not called, so it would be skipped
        raise TypeError(f"{what} cannot build {cls.__name__}: it has a __post_init__")
    new = cls.__new__
    if new is not object.__new__ and getattr(new, "_frame_new_of", None) is not cls:  # nor a foreign __new__
        raise TypeError(f"{what} cannot build {cls.__name__}: it has its own __new__")
    for f in fields:
        if not f.init or f.kw_only:
            raise TypeError(f"{what} does not handle field {cls.__name__}.{f.name} (init/kw_only)")
        if f.name in _MAKER_NAMES or f.name.startswith(("_d_", "_f_")):  # the generated code's own names
            raise TypeError(f"{what} cannot build {cls.__name__}: field name {f.name!r} is reserved")
    return fields


def _twin_code(cls: type, fields: tuple[Any, ...], twin_suffix: str) -> tuple[list[str], list[str], dict[str, Any]]:
    """Parameters (the dataclass ``__init__``'s, defaults and factories included), the body
    that builds the object in a plain twin and makes it a ``cls``, and its namespace."""
    twin = type(f"_{cls.__name__}{twin_suffix}", (), {"__slots__": tuple(f.name for f in fields)})
    params, body = [], ["    o = _twin()"]
    ns: dict[str, Any] = {"_NOF": _NO_FACTORY_VALUE, "_twin": twin, "_cls": cls}
    for f in fields:
        if f.default is not dataclasses.MISSING:
            ns[f"_d_{f.name}"] = f.default
            params.append(f"{f.name}=_d_{f.name}")
            body.append(f"    o.{f.name} = {f.name}")
        elif f.default_factory is not dataclasses.MISSING:
            ns[f"_f_{f.name}"] = f.default_factory
            params.append(f"{f.name}=_NOF")
            body.append(f"    o.{f.name} = _f_{f.name}() if {f.name} is _NOF else {f.name}")
        else:
            params.append(f.name)
            body.append(f"    o.{f.name} = {f.name}")
    body += ["    o.__class__ = _cls", "    return o"]
    return params, body, ns


def _maker(cls: type[_T]) -> Callable[..., _T]:
    """A constructor of ``cls`` for the tick's hot sites, without the class call.

    Why: a frozen class's own ``__setattr__`` keeps CPython from specialising slot stores
    (every ``_fast_init`` store is a descriptor call), and ``cls(...)`` adds the type call.
    The maker stores the fields into a plain twin with the same slots (specialised
    ``STORE_ATTR_SLOT``) and then makes it an instance of ``cls`` (``__class__`` assignment,
    allowed because the layouts are the same: CPython checks that and raises otherwise).
    The result is an ordinary ``cls`` instance: same fields, defaults, default factories,
    frozen (assigning a field raises ``FrozenInstanceError``), equal and hashing as one made
    by ``cls(...)``; ``tests/foundation/test_signals_maker.py`` pins that. SampleMeta
    0.49 -> 0.2 us, DeviceHealth 1.4 -> 0.35 (warm, this machine).
    """
    fields = _check_swappable(cls, "_maker")
    params, body, ns = _twin_code(cls, fields, "Twin")
    src = f"def make_{cls.__name__}({', '.join(params)}):\n" + "\n".join(body) + "\n"
    # a file name of its own: profiles tell the makers apart (all "<string>:1" otherwise)
    exec(compile(src, f"<make_{cls.__name__}>", "exec"), ns)  # built above from the class's own field names
    make: Callable[..., _T] = ns[f"make_{cls.__name__}"]
    make.__qualname__ = make.__name__
    make.__module__ = cls.__module__
    return make


def _fast_new(cls: type[_T]) -> type[_T]:
    """Make the class call ``cls(...)`` build the frame as :func:`_maker` does.

    Why: ``cls(...)`` with ``_fast_init``'s ``__init__`` costs the type call plus one slot
    descriptor call per field (the frozen ``__setattr__`` keeps CPython 3.11 from
    specialising the stores): ControllerOutput 2.5 us, EstimatedState 1.7, ControlInputs 1.2
    (warm, this machine), and the controller tick builds one of each, in code that calls the
    class (plugins, the estimator). Here ``__new__`` is the maker's body (a plain twin's
    specialised slot stores, then ``__class__`` set to ``cls``, which CPython allows only
    for the same layout) and ``__init__`` is ``object.__init__`` (nothing left to do):
    0.9 / 0.7 / 0.5 us in the same process (docs/decisions/performance.md, "Controller,
    fifth step").

    The object is the same as before: an ordinary, frozen, slotted ``cls`` instance with the
    same parameters, defaults, default factories, values, equality, hash and repr;
    ``dataclasses.replace`` calls the class. What changes with it:
    - pickling and ``copy`` go through ``__reduce__`` (the class called with the field values:
      the default reduction would call ``cls.__new__(cls)`` without them);
    - the class cannot be subclassed (``TypeError`` at the subclass's definition): a subclass
      would inherit this ``__new__`` with the parent's fields only and ``object.__init__``,
      and a subclass could also turn a field into a property that reads differently each
      time, which is what frozen frames exist to rule out (README "Safety").
    ``tests/control/test_signals_fast_init.py`` pins all of it.
    """
    fields = _check_swappable(cls, "_fast_new")
    params, body, ns = _twin_code(cls, fields, "NewTwin")
    name = cls.__name__
    # _c is always cls: the class call passes it; a direct cls.__new__(other) is refused
    body.insert(0, f"    if _c is not _cls:\n        raise TypeError(f'{name}.__new__({{_c!r}}): not {name}')")
    names = ", ".join(f"self.{f.name}" for f in fields)
    src = (f"def {name}(_c, {', '.join(params)}):\n" + "\n".join(body) + "\n"
           f"def __reduce__(self):\n    return (_cls, ({names}{',' if len(fields) == 1 else ''}))\n")
    exec(compile(src, f"<{name}.__new__>", "exec"), ns)  # built above from the class's own field names
    new = ns[name]
    # the function is named as the class, so a wrong call reads "EstimatedState() missing 1
    # required positional argument: 'q'", as the class call's did ("__init__() ...")
    new.__qualname__ = name
    new.__module__ = cls.__module__
    new._frame_new_of = cls
    reduce = ns["__reduce__"]
    reduce.__qualname__ = f"{cls.__qualname__}.__reduce__"
    reduce.__module__ = cls.__module__

    def refuse_subclass(sub: type, **kwargs: Any) -> None:
        raise TypeError(f"{name} cannot be subclassed ({sub.__name__}): frames are final "
                        "(framework/signals._fast_new)")

    cls.__new__ = staticmethod(new)  # type: ignore[method-assign]
    cls.__init__ = object.__init__  # type: ignore[method-assign]
    cls.__reduce__ = reduce  # type: ignore[method-assign]
    cls.__init_subclass__ = classmethod(refuse_subclass)  # type: ignore[assignment]
    return cls

#: Joint names of the prosthesis subsystem, in model order after the base.
JOINT_NAMES: tuple[str, ...] = ("knee", "ankle")
#: Generalised coordinates of the prosthesis equivalent subsystem.
SUBSYSTEM_COORDINATES: tuple[str, ...] = ("base_x", "base_z", "base_pitch", "knee", "ankle")


class Health(enum.IntEnum):
    """Health of one sample or device."""

    OK = 0
    STALE = 1
    FAULT = 2


class Domain(enum.IntEnum):
    """Hybrid domain of the prosthesis gait."""

    STANCE = 0
    NON_STANCE = 1


@_fast_new
@dataclass(frozen=True, slots=True)
class SampleMeta:
    """Bookkeeping every sensor sample carries.

    ``t_sample_s`` is when the quantity was measured and ``t_receive_s`` when the
    loop's process received it, both on the loop clock (simulated clock in sim).
    """

    t_sample_s: float
    t_receive_s: float
    seq: int
    health: Health = Health.OK
    reason: str = ""

    def age_s(self, now_s: float) -> float:
        return now_s - self.t_sample_s


NO_SAMPLE = SampleMeta(t_sample_s=float("-inf"), t_receive_s=float("-inf"), seq=-1,
                       health=Health.STALE, reason="no sample yet")


@_fast_new
@dataclass(frozen=True, slots=True)
class JointState:
    """Output-side state of one actuated joint."""

    name: str
    position_rad: float
    velocity_rad_s: float
    torque_nm: float
    meta: SampleMeta


@_fast_new
@dataclass(frozen=True, slots=True)
class Wrench:
    """Six-axis wrench in the sensor frame (load cell)."""

    fx_n: float
    fy_n: float
    fz_n: float
    mx_nm: float
    my_nm: float
    mz_nm: float
    meta: SampleMeta

    def as_array(self) -> FloatArray:
        return np.array([self.fx_n, self.fy_n, self.fz_n, self.mx_nm, self.my_nm, self.mz_nm])


@_fast_new
@dataclass(frozen=True, slots=True)
class InsoleFrame:
    """Insole pressure map and its summary.

    ``cells_kpa`` has one pressure per cell (101 for the Tactilus SP049).
    ``fz_n`` is the vertical ground force (>= 0), ``my_nm`` the pitch moment of
    the ground force about the ankle axis (positive when the CoP is in front of
    the ankle: ``my = fz * cop_x``), and the CoP is in the foot frame with its
    origin under the ankle (x forward, y left), metres.
    """

    cells_kpa: FloatArray
    fz_n: float
    my_nm: float
    cop_x_m: float
    cop_y_m: float
    meta: SampleMeta
    saturated: bool = False


@_fast_new
@dataclass(frozen=True, slots=True)
class ImuSample:
    """IMU on the socket adapter: orientation quaternion (w, x, y, z), rates, accel."""

    quat_wxyz: FloatArray
    gyro_rad_s: FloatArray
    accel_m_s2: FloatArray
    meta: SampleMeta

    @property
    def pitch_rad(self) -> float:
        """Sagittal pitch of the sensor (rotation about y), from the quaternion."""
        w, x, y, z = (float(v) for v in self.quat_wxyz)
        return float(np.arctan2(2.0 * (w * y - z * x), 1.0 - 2.0 * (x * x + y * y)))

    @property
    def pitch_rate_rad_s(self) -> float:
        return float(self.gyro_rad_s[1])


@_fast_new
@dataclass(frozen=True, slots=True)
class DeviceHealth:
    """What every device reports about itself."""

    name: str
    health: Health
    rate_hz: float
    age_s: float
    received: int
    lost: int
    errors: int
    reason: str = ""


@_fast_new
@dataclass(frozen=True, slots=True)
class SensorFrame:
    """Everything the loop read in one tick, snapshotted at ``t_s``."""

    t_s: float
    joints: dict[str, JointState]
    load_cell: Wrench | None
    insole: InsoleFrame | None
    imu: ImuSample | None
    devices: tuple[DeviceHealth, ...] = ()


@_fast_new
@dataclass(frozen=True, slots=True)
class EstimatedState:
    """State of the prosthesis equivalent subsystem.

    ``q`` and ``qd`` are ordered as :data:`SUBSYSTEM_COORDINATES`
    (socket base x, z [m], pitch [rad], knee, ankle [rad]).
    ``socket_wrench`` is the planar interaction force F_f applied by the human
    on the prosthesis at the socket, in the world frame: (fx [N], fz [N], my [N m]).
    ``ground`` is the measured planar ground wrench at the ankle: (fx, fz, my);
    fx is NaN when unmeasured (the insole sees no shear).
    """

    t_s: float
    q: FloatArray
    qd: FloatArray
    domain: Domain
    phase: float
    socket_wrench: FloatArray
    ground: FloatArray
    in_contact: bool
    valid: bool = True
    reason: str = ""
    #: the non-stance duration the phase runs over (the estimator adapts it to the last
    #: stance); NaN when the estimator has no gait. The QP's swing tau-dot is 1 / this.
    non_stance_duration_s: float = math.nan


@_fast_new
@dataclass(frozen=True, slots=True)
class JointCommand:
    """Torques to write to the actuators, output side, N m."""

    t_s: float
    torque_nm: dict[str, float]
    enabled: bool = True


class QpStatus(enum.IntEnum):
    """Outcome of a controller's optimisation (NOT_APPLICABLE for non-QP controllers)."""

    NOT_APPLICABLE = 0
    SOLVED = 1
    INFEASIBLE = 2
    FAILED = 3
    MAX_ITER = 4


@_fast_new
@dataclass(frozen=True, slots=True)
class ControllerOutput:
    """One controller's decision for one tick.

    ``clf_v`` is V, ``clf_vdot`` its derivative, ``clf_bound`` the bound
    ``-gamma/eps * V`` and ``delta`` the relaxation. NaN where not applicable.
    ``desired_rad`` / ``desired_vel_rad_s`` give the tracked set-point per joint.
    """

    torque_nm: dict[str, float]
    clf_v: float = float("nan")
    clf_vdot: float = float("nan")
    clf_bound: float = float("nan")
    delta: float = float("nan")
    qp_status: QpStatus = QpStatus.NOT_APPLICABLE
    qp_iterations: int = 0
    solve_time_s: float = 0.0
    desired_rad: dict[str, float] = field(default_factory=dict)
    desired_vel_rad_s: dict[str, float] = field(default_factory=dict)
    ok: bool = True
    reason: str = ""
    #: stance sub-domain of a multi-contact controller (plugins/knee_ankle_id_clf_qp.ContactDomain), -1 = none
    contact_domain: int = -1


# Makers for the sites that build frames every tick (the HAL's reads, the loop's estimate, the
# joint controllers): see _maker. Everything else calls the classes.
make_sample_meta: Callable[..., SampleMeta] = _maker(SampleMeta)
make_joint_state: Callable[..., JointState] = _maker(JointState)
make_device_health: Callable[..., DeviceHealth] = _maker(DeviceHealth)
make_sensor_frame: Callable[..., SensorFrame] = _maker(SensorFrame)
make_estimated_state: Callable[..., EstimatedState] = _maker(EstimatedState)
make_controller_output: Callable[..., ControllerOutput] = _maker(ControllerOutput)
make_joint_command: Callable[..., JointCommand] = _maker(JointCommand)
