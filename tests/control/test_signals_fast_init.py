"""The frames' class call (framework/signals._fast_new: ``__new__`` builds the frame in a
plain twin, ``__init__`` is ``object.__init__``; ControlInputs too) builds the same objects as
the dataclass-generated ``__init__``: same parameters and defaults, same field values, default
factories called per instance, still frozen and slotted; pickling and copies give equal
frames; subclassing is refused."""

from __future__ import annotations

import copy
import dataclasses
import inspect
import math
import pickle
import random

import numpy as np
import pytest

from framework import signals
from framework.controller import ControlInputs
from framework.signals import ControllerOutput, EstimatedState, QpStatus
from tests.frames import same_fields

FRAMES = [obj for obj in vars(signals).values()
          if isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__module__ == signals.__name__]
#: the frames and the controllers' per-tick inputs (framework/controller.py), all built by _fast_new
BUILT = [*FRAMES, ControlInputs]


def _plain(cls: type) -> type:
    """The same fields as a plain frozen, slotted dataclass (the generated ``__init__``)."""
    specs = []
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            specs.append((f.name, f.type, dataclasses.field(default=f.default)))
        elif f.default_factory is not dataclasses.MISSING:
            specs.append((f.name, f.type, dataclasses.field(default_factory=f.default_factory)))
        else:
            specs.append((f.name, f.type))
    return dataclasses.make_dataclass(cls.__name__, specs, frozen=True, slots=True)


def test_every_frame_has_the_fast_new() -> None:
    assert len(FRAMES) == 10
    for cls in BUILT:
        assert cls.__new__._frame_new_of is cls, cls.__name__
        assert cls.__init__ is object.__init__, cls.__name__
        assert "_twin" in cls.__new__.__code__.co_names, cls.__name__


@pytest.mark.parametrize("cls", BUILT, ids=lambda c: c.__name__)
def test_same_parameters_and_defaults(cls: type) -> None:
    fast = inspect.signature(cls).parameters
    plain = inspect.signature(_plain(cls)).parameters
    assert list(fast) == list(plain)
    for name, p in plain.items():
        if p.default is inspect.Parameter.empty:
            assert fast[name].default is inspect.Parameter.empty, name
        elif repr(p.default) != "<factory>":
            assert fast[name].default is p.default or fast[name].default == p.default, name


@pytest.mark.parametrize("cls", BUILT, ids=lambda c: c.__name__)
def test_same_values_required_only(cls: type) -> None:
    required = [f for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    args = [object() for _ in required]
    a, b = cls(*args), _plain(cls)(*args)
    for f in dataclasses.fields(cls):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(vb, float) and math.isnan(vb):
            assert isinstance(va, float) and math.isnan(va), f.name
        else:
            assert va == vb and type(va) is type(vb), f.name
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(a, dataclasses.fields(cls)[0].name, 1)
    assert not hasattr(a, "__dict__")


def test_controller_output_values_factories_and_pickle() -> None:
    out = ControllerOutput({"knee": 1.5}, clf_v=2.0, qp_status=QpStatus.SOLVED, qp_iterations=7,
                           desired_rad={"knee": 0.25})
    assert (out.torque_nm, out.clf_v, out.qp_status, out.qp_iterations) == ({"knee": 1.5}, 2.0, QpStatus.SOLVED, 7)
    assert out.desired_rad == {"knee": 0.25} and out.desired_vel_rad_s == {}
    assert math.isnan(out.clf_vdot) and out.contact_domain == -1 and out.reason == ""
    other = ControllerOutput({"knee": 0.0})
    assert other.desired_rad == {} and other.desired_rad is not ControllerOutput({"knee": 0.0}).desired_rad
    # an explicit None stays None (as with the generated __init__), it is not replaced by {}
    assert ControllerOutput({}, desired_rad=None).desired_rad is None  # type: ignore[arg-type]
    assert repr(pickle.loads(pickle.dumps(out))) == repr(out)
    assert dataclasses.replace(out, clf_v=3.0).clf_v == 3.0
    with pytest.raises(TypeError):
        ControllerOutput()  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        ControllerOutput({}, bogus=1.0)  # type: ignore[call-arg]


def test_estimated_state_keyword_and_positional() -> None:
    q = np.arange(5.0)
    s = EstimatedState(0.5, q, q, signals.Domain.STANCE, 0.3, q[:3], q[:3], True, valid=False, reason="x")
    assert s.q is q and s.valid is False and s.reason == "x" and math.isnan(s.non_stance_duration_s)
    k = EstimatedState(t_s=0.5, q=q, qd=q, domain=signals.Domain.STANCE, phase=0.3, socket_wrench=q[:3],
                       ground=q[:3], in_contact=True, non_stance_duration_s=1.25)
    assert k.qd is q and k.valid is True and k.reason == "" and k.non_stance_duration_s == 1.25


def _values(rng: random.Random, n: int) -> list[object]:
    return [rng.choice([rng.uniform(-1e3, 1e3), rng.randint(-5, 10**6), math.nan, -0.0, math.inf, None,
                        "r" * rng.randint(0, 3), {"knee": rng.random()}, (1.0, 2.0)]) for _ in range(n)]


@pytest.mark.parametrize("cls", BUILT, ids=lambda c: c.__name__)
def test_random_values_as_the_generated_init(cls: type) -> None:
    """The class call against the dataclass-generated __init__ of the same fields: 300 random
    argument sets, all fields or only the required ones, positional and keyword; each object
    frozen (every field refuses assignment and deletion), without a __dict__, with the same
    repr; default factories called per object."""
    rng = random.Random(23)
    fields = dataclasses.fields(cls)
    plain = _plain(cls)
    n_required = sum(f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING for f in fields)
    for _ in range(300):
        n = rng.choice([n_required, len(fields), rng.randint(n_required, len(fields))])
        values = _values(rng, n)
        a, b = cls(*values), plain(*values)
        for f in fields:
            va, vb = getattr(a, f.name), getattr(b, f.name)
            assert va is vb or (isinstance(vb, float) and math.isnan(vb)) or va == vb, f.name
        assert repr(a).split("(", 1)[1] == repr(b).split("(", 1)[1]
        kw = {f.name: v for f, v in zip(fields, values, strict=False)}
        same_fields(cls(**kw), a)
        assert not hasattr(a, "__dict__")
        name = rng.choice(fields).name
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(a, name, 1)
        with pytest.raises(dataclasses.FrozenInstanceError):
            delattr(a, name)
    for f in fields:
        if f.default_factory is not dataclasses.MISSING:
            x, y = cls(*[0] * n_required), cls(*[0] * n_required)
            assert getattr(x, f.name) == f.default_factory() and getattr(x, f.name) is not getattr(y, f.name)


@pytest.mark.parametrize("cls", BUILT, ids=lambda c: c.__name__)
def test_pickle_copy_and_replace_give_equal_frames(cls: type) -> None:
    rng = random.Random(5)
    fields = dataclasses.fields(cls)
    for _ in range(50):
        a = cls(*_values(rng, len(fields)))
        for b in (pickle.loads(pickle.dumps(a)), pickle.loads(pickle.dumps(a, protocol=0)), copy.copy(a),
                  copy.deepcopy(a)):
            same_fields(b, a)
        shallow = copy.copy(a)
        assert all(getattr(shallow, f.name) is getattr(a, f.name) for f in fields)
        name = rng.choice(fields).name
        replaced = dataclasses.replace(a, **{name: "new"})
        assert type(replaced) is cls and getattr(replaced, name) == "new"
    q = np.arange(5.0)
    s = EstimatedState(0.5, q, q, signals.Domain.STANCE, 0.3, q[:3], q[:3], True)
    deep = copy.deepcopy(s)
    assert deep.q is not q and deep.q is deep.qd and np.array_equal(deep.q, q)  # one memo: shared stays shared


@pytest.mark.parametrize("cls", BUILT, ids=lambda c: c.__name__)
def test_wrong_calls_are_named_type_errors(cls: type) -> None:
    fields = dataclasses.fields(cls)
    with pytest.raises(TypeError, match=rf"^{cls.__name__}\(\) missing"):
        cls()
    with pytest.raises(TypeError, match=rf"^{cls.__name__}\(\) got an unexpected keyword argument 'bogus'"):
        cls(*[0] * len(fields), bogus=1)
    with pytest.raises(TypeError, match=rf"^{cls.__name__}\(\) takes"):
        cls(*[0] * (len(fields) + 1))
    with pytest.raises(TypeError, match=f"not {cls.__name__}"):  # __new__ builds its own class only
        cls.__new__(dict, *[0] * len(fields))


@pytest.mark.parametrize("cls", BUILT, ids=lambda c: c.__name__)
def test_subclassing_is_refused(cls: type) -> None:
    with pytest.raises(TypeError, match=f"{cls.__name__} cannot be subclassed"):
        type("Sub", (cls,), {})
    with pytest.raises(TypeError, match=f"{cls.__name__} cannot be subclassed"):
        dataclasses.make_dataclass("Sub", [("extra", int, dataclasses.field(default=0))], bases=(cls,),
                                   frozen=True)


def test_fast_new_refuses_what_it_cannot_build() -> None:
    @dataclasses.dataclass(frozen=True, slots=True)
    class Checked:
        a: float

        def __post_init__(self) -> None:  # would be skipped
            pass

    with pytest.raises(TypeError, match="__post_init__"):
        signals._fast_new(Checked)

    @dataclasses.dataclass(frozen=True, slots=True)
    class Reserved:
        _c: float  # the generated __new__'s own first parameter

    with pytest.raises(TypeError, match="'_c' is reserved"):
        signals._fast_new(Reserved)

    @dataclasses.dataclass(frozen=True)
    class NoSlots:
        a: float

    with pytest.raises(TypeError, match="NoSlots"):
        signals._fast_new(NoSlots)
