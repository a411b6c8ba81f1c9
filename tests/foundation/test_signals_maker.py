"""The frames' makers (framework/signals._maker: a plain twin's slots stored, then its class
set to the frame's) build the same objects as the class call: the same type, field values,
defaults and default factories, equality, hash, repr, pickling, and still frozen: a plugin
that assigns a field of a frame it is handed gets ``FrozenInstanceError``."""

from __future__ import annotations

import dataclasses
import math
import pickle
import random
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from framework import signals
from framework.config.loader import load_config
from framework.loop import ControlLoop
from framework.signals import (
    ControllerOutput,
    DeviceHealth,
    EstimatedState,
    Health,
    JointCommand,
    JointState,
    SampleMeta,
    SensorFrame,
)
from tests.frames import same_fields

MAKERS: list[tuple[type, Any]] = [
    (SampleMeta, signals.make_sample_meta),
    (JointState, signals.make_joint_state),
    (DeviceHealth, signals.make_device_health),
    (SensorFrame, signals.make_sensor_frame),
    (EstimatedState, signals.make_estimated_state),
    (ControllerOutput, signals.make_controller_output),
    (JointCommand, signals.make_joint_command),
]
IDS = [cls.__name__ for cls, _ in MAKERS]
ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(("cls", "make"), MAKERS, ids=IDS)
def test_required_only_same_values_defaults_and_frozen(cls: type, make: Any) -> None:
    fields = dataclasses.fields(cls)
    required = [f for f in fields if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    args = [object() for _ in required]
    a, b = make(*args), cls(*args)
    same_fields(a, b)
    assert type(a) is cls and isinstance(a, cls) and dataclasses.is_dataclass(a)
    assert not hasattr(a, "__dict__")
    for f in fields:  # every field refuses assignment, and deletion, as the class call's object does
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(a, f.name, 1)
        with pytest.raises(dataclasses.FrozenInstanceError):
            delattr(a, f.name)
    errors = set()
    for obj in (a, b):  # a name that is no field: refused the same way as the class call's object
        with pytest.raises((AttributeError, TypeError)) as caught:
            obj.not_a_field = 1
        errors.add((type(caught.value), str(caught.value)))
    assert len(errors) == 1
    same_fields(a, b)  # unchanged by the refused writes


@pytest.mark.parametrize(("cls", "make"), MAKERS, ids=IDS)
def test_every_field_given_random_values_positional_and_keyword(cls: type, make: Any) -> None:
    rng = random.Random(13)
    fields = dataclasses.fields(cls)
    for _ in range(200):
        values = [rng.choice([rng.uniform(-1e3, 1e3), rng.randint(-5, 10**6), math.nan, -0.0, math.inf,
                              "r" * rng.randint(0, 3), {"knee": rng.random()}, None]) for _ in fields]
        a, b = make(*values), cls(*values)
        same_fields(a, b)
        assert repr(a) == repr(b)
        kw = {f.name: v for f, v in zip(fields, values, strict=True)}
        same_fields(make(**kw), cls(**kw))
    hashable = [1.5, 2.5, 3, Health.STALE, "x", 0, 0, ""][:len(fields)]
    if cls in (SampleMeta, DeviceHealth):  # all fields hashable: equal and the same hash
        a, b = make(*hashable[:len(fields)]), cls(*hashable[:len(fields)])
        assert a == b and hash(a) == hash(b) and a != make(9.0, *hashable[1:len(fields)])


@pytest.mark.parametrize(("cls", "make"), MAKERS, ids=IDS)
def test_wrong_arguments_are_type_errors(cls: type, make: Any) -> None:
    with pytest.raises(TypeError):
        make()
    required = [f for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    with pytest.raises(TypeError):
        make(*[0] * len(required), bogus=1)
    with pytest.raises(TypeError):
        make(*[0] * (len(dataclasses.fields(cls)) + 1))


def test_factories_per_instance_pickle_replace() -> None:
    out = signals.make_controller_output({"knee": 1.5}, clf_v=2.0, qp_iterations=7)
    other = signals.make_controller_output({"knee": 0.0})
    assert out.desired_rad == {} and out.desired_rad is not other.desired_rad
    assert out.desired_vel_rad_s is not other.desired_vel_rad_s
    assert signals.make_controller_output({}, desired_rad=None).desired_rad is None
    assert math.isnan(out.clf_vdot) and out.ok is True and out.contact_domain == -1
    assert repr(pickle.loads(pickle.dumps(out))) == repr(out)
    replaced = dataclasses.replace(out, clf_v=3.0)
    assert replaced.clf_v == 3.0 and type(replaced) is ControllerOutput
    q = np.arange(5.0)
    s = signals.make_estimated_state(0.5, q, q, signals.Domain.STANCE, 0.3, q[:3], q[:3], True)
    assert s.q is q and s.valid is True and s.reason == "" and math.isnan(s.non_stance_duration_s)
    meta = signals.make_sample_meta(1.0, 2.0, 3)
    assert meta.health is Health.OK and meta.reason == "" and meta.age_s(4.0) == 3.0
    assert pickle.loads(pickle.dumps(meta)) == meta == SampleMeta(1.0, 2.0, 3)


def test_maker_refuses_a_class_it_cannot_swap() -> None:
    @dataclasses.dataclass(frozen=True)  # no slots: a __dict__ layout, not the twin's
    class NoSlots:
        a: float

    with pytest.raises(TypeError, match="NoSlots"):
        signals._maker(NoSlots)

    @dataclasses.dataclass(frozen=True, slots=True)
    class Checked:  # its __post_init__ would be skipped by a maker
        a: float

        def __post_init__(self) -> None:
            if self.a < 0:
                raise ValueError("a < 0")

    with pytest.raises(TypeError, match="__post_init__"):
        signals._maker(Checked)
    with pytest.raises(TypeError, match="__post_init__"):  # nor may the fast __init__ skip it
        signals._fast_init(Checked)

    @dataclasses.dataclass(frozen=True, slots=True)
    class Shadowing:  # a field named as the generated code's own local would read itself
        o: float

    @dataclasses.dataclass(frozen=True, slots=True)
    class Prefixed:
        _f_a: float

    @dataclasses.dataclass(frozen=True, slots=True)
    class KeywordOnly:
        a: float
        b: float = dataclasses.field(default=0.0, kw_only=True)

    @dataclasses.dataclass(frozen=True, slots=True)
    class Hidden:
        a: float
        b: float = dataclasses.field(default=0.0, init=False)

    for cls, words in ((Shadowing, "'o' is reserved"), (Prefixed, "'_f_a' is reserved"),
                       (KeywordOnly, "KeywordOnly.b (init/kw_only)"), (Hidden, "Hidden.b (init/kw_only)")):
        with pytest.raises(TypeError, match=words.replace("(", r"\(").replace(")", r"\)")):
            signals._maker(cls)

    class WithNew:
        __slots__ = ("a",)
        a: float

        def __new__(cls, *args: Any) -> WithNew:
            raise RuntimeError("never built")

    with pytest.raises(TypeError, match="own __new__"):
        signals._maker(dataclasses.dataclass(frozen=True)(WithNew))


def test_a_plugin_assigning_a_frame_field_gets_an_error() -> None:
    """The frames a plugin sees on the bench stand (made by the makers) refuse writes."""
    cfg = load_config(ROOT / "configs" / "bench_stand.yaml", ["duration_s=0.003", "scheduler.rate_hz=1000",
                                                               "scheduler.realtime=false"])
    loop = ControlLoop.from_config(cfg, telemetry=False)
    seen: list[str] = []
    slot = loop.manager.slots[loop.manager.order[0]]
    active = slot.candidates[slot.active_name]
    original = active.update

    def meddling(inputs: Any) -> Any:
        output = original(inputs)
        knee = inputs.sensors.joints["knee"]
        for target, name in ((knee, "position_rad"), (knee.meta, "seq"), (inputs.sensors.devices[0], "received"),
                             (inputs.sensors, "t_s"), (inputs.state, "phase"), (output, "torque_nm")):
            try:
                setattr(target, name, 0)
            except dataclasses.FrozenInstanceError as exc:
                seen.append(f"{type(target).__name__}.{name}: {exc}")
        return output

    active.update = meddling  # type: ignore[method-assign]
    loop.services.start()
    loop.hal.start()
    try:
        for i in range(3):
            loop.tick(i, i * loop.dt, 0.0)
    finally:
        loop.hal.stop()
        loop.services.stop()
    names = ["JointState.position_rad", "SampleMeta.seq", "DeviceHealth.received", "SensorFrame.t_s",
             "EstimatedState.phase", "ControllerOutput.torque_nm"]
    assert len(seen) == 18
    for text, name in zip(seen, names * 3, strict=True):
        assert text.startswith(name) and f"'{name.split('.')[1]}'" in text, text
