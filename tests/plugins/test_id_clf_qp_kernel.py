"""The compiled QP tick (plugins/_kernels.qp_tick, ``kernel: true``) against the numpy tick
it replaces (``kernel: false``): the same bits in every output and in every array the solver
reads (H, f, A, both bounds, the senses), on random ticks (stance on the heel, the sole and
the toe, swing, saturated boxes, slew windows) and on the ticks of a recorded lockstep trial
(docs/decisions/performance.md, "Controller, compiled"; the written criterion for changed
bits was not needed)."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import plugins.id_clf_qp as id_clf_qp
from framework.config.device import DeviceSpec
from framework.config.loader import load_config
from framework.config.models import SafetyConfig
from framework.controller import ControlInputs, ControllerContext
from framework.gait import Gait
from framework.limits import joint_limits
from framework.loop import ControlLoop
from framework.model import DeviceModel
from framework.signals import ControllerOutput, Domain, EstimatedState, SensorFrame
from plugins import _kernels
from plugins.id_clf_qp import IdClfQp, IdClfQpForceEstimate, IdClfQpNoSensor
from tests.control.knee_qp import GAIT, SUBJECT, make_knee_qp
from tests.control.states import stance_state, swing_state

ROOT = Path(__file__).resolve().parents[2]

CASES = [
    (IdClfQp, {}),
    (IdClfQp, {"contact_point": "sole"}),
    (IdClfQp, {"torque_limit_scale": 0.1}),  # the box binds
    (IdClfQp, {"clf_mode": "cost"}),
    (IdClfQpNoSensor, {}),
    (IdClfQpNoSensor, {"swing_socket": "pinned"}),
    (IdClfQpForceEstimate, {}),
]
IDS = ["sensed-pivot", "sensed-sole", "saturated", "clf-cost", "no-sensor", "pinned-swing", "force-estimate"]


def _states(device: DeviceSpec, gait: Gait, n: int, seed: int) -> list[EstimatedState]:
    """Swing and stance states; stance with the foot pitched by up to 0.15 rad either way, so
    the contact is at the heel, the sole point or the toe (FLAT_FOOT_RAD 0.02)."""
    rng = np.random.default_rng(seed)
    m = DeviceModel(device)
    out = []
    for i in range(n):
        if i % 3 == 0:
            out.append(swing_state(gait, rng.uniform(0.02, 0.98), rng, 0.4))
            continue
        st = stance_state(m, gait, rng.uniform(0.02, 0.98), rng, noise=0.3)
        q = st.q.copy()
        q[2] += rng.uniform(-0.15, 0.15)
        out.append(EstimatedState(st.t_s, q, st.qd, st.domain, st.phase, st.socket_wrench, st.ground, True))
    return out


def _inputs(st: EstimatedState, ankle: float) -> ControlInputs:
    return ControlInputs(st.t_s, 1 / 166, st, SensorFrame(st.t_s, {}, None, None, None), {"ankle": ankle})


def _solver_inputs(c: IdClfQp) -> list[bytes]:
    b = c.backend
    assert isinstance(b, id_clf_qp.DaqpNative)
    return [c._h.tobytes(), c._f.tobytes(), b.A.tobytes(), b.bu.tobytes(), b.bl.tobytes(), b.sense.tobytes()]


def _bits(v: object) -> object:
    if isinstance(v, float):
        return np.float64(v).tobytes()  # -0.0 != 0.0, NaN == NaN
    if isinstance(v, dict):
        return {k: _bits(x) for k, x in v.items()}
    return v


def _agree(a: ControllerOutput, b: ControllerOutput) -> None:
    """Every field bit for bit, the solve's wall time aside."""
    for name in a.__slots__:
        if name != "solve_time_s":
            assert _bits(getattr(a, name)) == _bits(getattr(b, name)), name


#: the two compiled paths: ctrl_tick (output, PD and CLF terms inside; the default with the
#: switch blend off) and qp_tick alone (the output in Python: the path with the blend on)
KERNELS = ["ctrl_tick", "qp_tick"]


#: the module name each path calls (ctrl_tick through its compiled entry point)
CALLED = {"ctrl_tick": "ctrl_tick_entry", "qp_tick": "qp_tick"}


def _counting(monkeypatch: pytest.MonkeyPatch, kernel: str = "ctrl_tick") -> list[int]:
    calls = [0]
    kernel = CALLED[kernel]
    real = getattr(id_clf_qp, kernel)

    def counted(*args: Any) -> None:
        calls[0] += 1
        real(*args)

    monkeypatch.setattr(id_clf_qp, kernel, counted)
    return calls


def _compiled(cls: type[IdClfQp], device: DeviceSpec, kernel: str, **params: Any) -> IdClfQp:
    """A controller on the compiled path ``kernel`` (see KERNELS)."""
    c = make_knee_qp(cls, device, **params)
    assert c._fused and c._fused_output
    if kernel == "qp_tick":
        c._fused_output = False
    return c


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize(("cls", "params"), CASES, ids=IDS)
def test_kernel_tick_agrees_with_numpy_tick_on_random_ticks(device: DeviceSpec, gait: Gait, cls: type[IdClfQp],
                                                            params: dict[str, object], kernel: str,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _counting(monkeypatch, kernel)
    new = _compiled(cls, device, kernel, **params)
    old = make_knee_qp(cls, device, kernel=False, **params)
    assert new._fused and not old._fused
    n, rx_seen = 90, set()
    for st in _states(device, gait, n, 41):
        a, b = new.update(_inputs(st, 2.5)), old.update(_inputs(st, 2.5))
        _agree(a, b)
        assert _solver_inputs(new) == _solver_inputs(old)
        assert new.x_prev.tobytes() == old.x_prev.tobytes()
        rx_seen.add(np.sign(new._ws[_kernels.K_PIVOT_RX]))
        assert new._ws[_kernels.K_PIVOT_RX] == old._pivot_rx
    assert calls[0] == n  # the compiled tick ran on every tick
    if params.get("contact_point", "pivot") == "pivot" and cls is IdClfQp:
        assert rx_seen == {-1.0, 0.0, 1.0}  # heel, sole point and toe all exercised


@pytest.mark.parametrize("kernel", KERNELS)
def test_one_ulp_is_seen(device: DeviceSpec, gait: Gait, kernel: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """A kernel one ulp off in one input (the ankle torque) is seen by the same checks."""
    real = getattr(id_clf_qp, CALLED[kernel])

    def off(*args: Any) -> None:
        args = list(args)
        args[12] = float(np.nextafter(args[12], math.inf))  # u_ankle (argument 12 of both)
        real(*args)

    monkeypatch.setattr(id_clf_qp, CALLED[kernel], off)
    new = _compiled(IdClfQp, device, kernel)
    old = make_knee_qp(IdClfQp, device, kernel=False)
    seen = 0
    for st in _states(device, gait, 12, 42):
        new.update(_inputs(st, 2.5))
        old.update(_inputs(st, 2.5))
        seen += _solver_inputs(new) != _solver_inputs(old)
    assert seen >= 10  # (one ulp of u_ankle can vanish in -h + u_ankle)


def test_torque_box_is_a_per_tick_input(device: DeviceSpec, gait: Gait) -> None:
    """u_max changed after configure is the next tick's box, in both paths."""
    new = make_knee_qp(IdClfQp, device)
    old = make_knee_qp(IdClfQp, device, kernel=False)
    st = _states(device, gait, 2, 43)[1]
    for u_max in (80.0, 3.0):
        new.u_max = old.u_max = u_max
        a, b = new.update(_inputs(st, 2.5)), old.update(_inputs(st, 2.5))
        _agree(a, b)
        lb, ub = new.backend.buffers.lb, new.backend.buffers.ub  # type: ignore[union-attr]
        assert (lb[id_clf_qp.U], ub[id_clf_qp.U]) == (-u_max, u_max)
        assert abs(a.torque_nm["knee"]) <= u_max + 1e-9
    assert abs(a.torque_nm["knee"]) == pytest.approx(3.0)  # saturated at the small box


def test_slew_window_is_a_per_tick_input(device: DeviceSpec, gait: Gait) -> None:
    """With the run's limits and the torque written last tick, both paths plan in the same
    window (framework/limits.py), to the criterion, and the window binds on some ticks."""
    limits = joint_limits(SafetyConfig(), device, ("knee", "ankle"), 166.0)
    ctrls = []
    for kernel in (True, False):
        c = IdClfQp.from_params({"epsilon": 0.025, "kernel": kernel}, "knee")
        assert isinstance(c, IdClfQp)
        c.configure(ControllerContext("knee", 166.0, device, SUBJECT, GAIT, limits=limits))
        ctrls.append(c)
    new, old = ctrls
    assert new._fused and not old._fused and new.limits is not None
    rng = np.random.default_rng(46)
    bound = 0
    for st in _states(device, gait, 60, 46):
        applied = {"knee": float(rng.uniform(-60.0, 60.0))}
        inp = ControlInputs(st.t_s, 1 / 166, st, SensorFrame(st.t_s, {}, None, None, None), {"ankle": 2.5}, applied)
        a, b = new.update(inp), old.update(inp)
        _agree(a, b)
        low, high = new.limits.torque_window(applied["knee"], new.u_max)
        assert low <= a.torque_nm["knee"] <= high
        assert _solver_inputs(new) == _solver_inputs(old)
        bound += a.torque_nm["knee"] in (low, high)
    assert bound >= 5 and new.window_retries == old.window_retries == 0


def test_missing_forces_fail_before_the_kernel(device: DeviceSpec, gait: Gait,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _counting(monkeypatch)
    new = make_knee_qp(IdClfQp, device)
    st = _states(device, gait, 2, 44)[1]
    bad = EstimatedState(st.t_s, st.q, st.qd, st.domain, st.phase, np.full(3, math.nan), st.ground, True)
    out = new.update(_inputs(bad, 2.5))
    assert not out.ok and out.reason == "measured forces missing" and calls[0] == 0


def test_kernel_off_or_inapplicable_keeps_the_numpy_tick(device: DeviceSpec,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    assert _kernels.blas_agrees(seed=7)  # numba's BLAS products are numpy's bits here
    assert make_knee_qp(IdClfQp, device)._fused
    assert not make_knee_qp(IdClfQp, device, kernel=False)._fused
    assert not make_knee_qp(IdClfQp, device, warm_start=True)._fused  # the wrapper's warm start
    assert not make_knee_qp(IdClfQp, device, backend="quadprog")._fused
    monkeypatch.setattr(_kernels, "BLAS_AGREES", False)  # another BLAS build: the numpy tick
    assert not make_knee_qp(IdClfQp, device)._fused


def test_compiled_at_import_once(device: DeviceSpec, gait: Gait) -> None:
    """The signature is explicit: compiled (or loaded from the cache) at import, never on a
    tick; views and buffers of the controller give no second specialisation."""
    kernels = (_kernels.qp_tick, _kernels.ctrl_tick, _kernels.post_tick)
    assert [len(k.signatures) for k in kernels] == [1, 1, 1]
    # the compiled entry points
    assert id_clf_qp.ctrl_tick_entry is not _kernels.ctrl_tick
    assert id_clf_qp.post_tick_entry is not _kernels.post_tick
    for kernel in KERNELS:
        ctrl = _compiled(IdClfQp, device, kernel)
        for st in _states(device, gait, 4, 45):
            ctrl.update(_inputs(st, 1.0))
    assert [len(k.signatures) for k in kernels] == [1, 1, 1]


def test_output_kernel_with_a_socket_x_phase(device: DeviceSpec, gait: Gait,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """The phase's pitch terms are zero for a socket_x phase (no hip lever): ctrl_tick's
    branch for it against the numpy tick, bit for bit."""
    calls = _counting(monkeypatch)
    new, old = make_knee_qp(IdClfQp, device), make_knee_qp(IdClfQp, device, kernel=False)
    new._ws[_kernels.O_THIGH] = 0.0
    old._phase.thigh = 0.0
    n = 0
    for st in _states(device, gait, 30, 47):
        _agree(new.update(_inputs(st, 2.5)), old.update(_inputs(st, 2.5)))
        assert _solver_inputs(new) == _solver_inputs(old)
        n += 1
    assert calls[0] == n == 30


def test_switch_blend_keeps_the_output_in_python(device: DeviceSpec, gait: Gait,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """With the switch blend on, the output (and the blend's state) stays in Python: the
    compiled path is qp_tick alone, and it agrees with the numpy tick."""
    calls = _counting(monkeypatch, "qp_tick")
    new = make_knee_qp(IdClfQp, device, switch_blend_s=0.1)
    old = make_knee_qp(IdClfQp, device, kernel=False, switch_blend_s=0.1)
    assert new._fused and not new._fused_output
    for st in _states(device, gait, 30, 48):
        _agree(new.update(_inputs(st, 2.5)), old.update(_inputs(st, 2.5)))
    assert calls[0] == 30


def _copy_inputs(inp: ControlInputs) -> ControlInputs:
    """A deep copy; ``applied_nm`` is the loop's read-only view (not copyable): its values."""
    return ControlInputs(inp.t_s, inp.dt_s, copy.deepcopy(inp.state), copy.deepcopy(inp.sensors),
                         dict(inp.known_torques_nm), dict(inp.applied_nm))


def _record(ticks: int) -> list[ControlInputs]:
    """The knee QP's inputs over a lockstep trial of the rubber-floor config."""
    config = load_config(ROOT / "configs/sim_rubber_floor.yaml", [f"duration_s={ticks / 166.0 + 1.0}",
                                                                   "scheduler.realtime=false"])
    loop = ControlLoop.from_config(config, telemetry=False)
    inputs: list[ControlInputs] = []
    real_update = IdClfQp.update

    def rec_update(self: IdClfQp, inp: ControlInputs) -> ControllerOutput:
        if type(self) is IdClfQp and self.slot == "knee":
            inputs.append(_copy_inputs(inp))
        return real_update(self, inp)

    IdClfQp.update = rec_update  # type: ignore[method-assign]
    loop.services.start()
    loop.hal.start()
    try:
        i = 0
        while len(inputs) < ticks and loop.tick(i, i * loop.dt, 0.0):
            i += 1
    finally:
        IdClfQp.update = real_update  # type: ignore[method-assign]
        loop.hal.stop()
        loop.services.stop()
    return inputs


@pytest.fixture(scope="module")
def recorded() -> list[ControlInputs]:
    return _record(400)


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("cls", [IdClfQp, IdClfQpNoSensor, IdClfQpForceEstimate])
def test_kernel_tick_agrees_on_recorded_ticks(device: DeviceSpec, recorded: list[ControlInputs],
                                              cls: type[IdClfQp], kernel: str) -> None:
    new, old = _compiled(cls, device, kernel), make_knee_qp(cls, device, kernel=False)
    new.activate(recorded[0].state)
    old.activate(recorded[0].state)
    stance = solved = 0
    for inp in recorded:
        a, b = new.update(inp), old.update(inp)
        _agree(a, b)
        stance += inp.state.domain == Domain.STANCE
        solved += a.ok
    assert len(recorded) == 400 and 100 < stance < 350  # both domains in the replay
    assert solved >= 390


def test_the_compiled_tick_leaves_the_collector_alone(device: DeviceSpec, gait: Gait) -> None:
    """Net generation-0 allocations per update stay near zero (a call with exactly 20
    positional arguments counted one each in CPython 3.11: ctrl_tick had 20, and the
    collector then ran every ~700 ticks); no tracked objects are left behind."""
    import gc

    ctrl = make_knee_qp(IdClfQp, device)
    states = _states(device, gait, 60, 49)
    for st in states:
        ctrl.update(_inputs(st, 1.0))
    inputs = [_inputs(st, 1.0) for st in states] * 10
    gc.collect()
    gc.disable()
    try:
        gc.collect()
        count0, objects0 = gc.get_count()[0], len(gc.get_objects())
        for inp in inputs:
            ctrl.update(inp)
        grown = gc.get_count()[0] - count0
        del inp
        left = len(gc.get_objects()) - objects0
    finally:
        gc.enable()
    assert len(inputs) == 600 and grown < 60 and left <= 2


def test_outputs_built_positionally() -> None:
    """ctrl_tick's path and the estimator's compiled tick build ControllerOutput and
    EstimatedState with positional arguments (cheaper): the field order they rely on."""
    import dataclasses

    assert [f.name for f in dataclasses.fields(ControllerOutput)][:10] == [
        "torque_nm", "clf_v", "clf_vdot", "clf_bound", "delta", "qp_status", "qp_iterations",
        "solve_time_s", "desired_rad", "desired_vel_rad_s"]
    assert [f.name for f in dataclasses.fields(EstimatedState)] == [
        "t_s", "q", "qd", "domain", "phase", "socket_wrench", "ground", "in_contact", "valid", "reason",
        "non_stance_duration_s"]


def test_another_estimators_arrays_are_copied_not_misread(device: DeviceSpec, gait: Gait) -> None:
    """The compiled entry point reads an int64 array as float64 bits without an error; a state
    carrying int64 or strided q / qd (another estimator's, a replay's views) gets the same bits
    as its contiguous float64 copy; a wrong shape raises before the kernel, also the (1,), () and
    (1, 5) that model.compute broadcasts without an error."""
    st = _states(device, gait, 3, seed=11)[1]
    whole_q, whole_qd = np.round(st.q * 4.0) / 4.0, np.round(st.qd)  # values an int64 array holds exactly
    as_float = EstimatedState(st.t_s, whole_q, whole_qd, st.domain, st.phase, st.socket_wrench, st.ground, True)
    ref = _compiled(IdClfQp, device, "ctrl_tick").update(_inputs(as_float, 0.5))
    assert ref.ok
    ints = EstimatedState(st.t_s, np.round(whole_q).astype(np.int64), whole_qd.astype(np.int64), st.domain,
                          st.phase, st.socket_wrench, st.ground, True)
    ints_ref = EstimatedState(st.t_s, ints.q.astype(float), ints.qd.astype(float), st.domain, st.phase,
                              st.socket_wrench, st.ground, True)
    _agree(_compiled(IdClfQp, device, "ctrl_tick").update(_inputs(ints_ref, 0.5)),
           _compiled(IdClfQp, device, "ctrl_tick").update(_inputs(ints, 0.5)))
    wide = np.zeros((5, 2))
    wide[:, 0], wide[:, 1] = whole_q, whole_qd
    strided = EstimatedState(st.t_s, wide[:, 0], wide[:, 1], st.domain, st.phase, st.socket_wrench, st.ground,
                             True)
    assert not strided.q.flags.c_contiguous
    _agree(ref, _compiled(IdClfQp, device, "ctrl_tick").update(_inputs(strided, 0.5)))
    short = EstimatedState(st.t_s, st.q[:4].copy(), st.qd, st.domain, st.phase, st.socket_wrench, st.ground, True)
    with pytest.raises(ValueError, match=r"shape \(4,\)"):  # the manager's fallback names it
        _compiled(IdClfQp, device, "ctrl_tick").update(_inputs(short, 0.5))
    # shapes model.compute broadcasts without an error: refused before the kernel reads past them
    for bad in (np.array([0.1]), np.array(0.1), st.q[None, :].copy()):
        odd = EstimatedState(st.t_s, bad, st.qd, st.domain, st.phase, st.socket_wrench, st.ground, True)
        with pytest.raises(ValueError, match=r"shapes"):
            _compiled(IdClfQp, device, "ctrl_tick").update(_inputs(odd, 0.5))
