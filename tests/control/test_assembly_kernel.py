"""The compiled assembly (plugins/_kernels.assemble_small) writes the same QP, bit for bit,
as the numpy assembly it replaces in the common case, and is really taken."""

from __future__ import annotations

import numpy as np
import pytest

import plugins.id_clf_qp as id_clf_qp
from framework.config.device import DeviceSpec
from framework.controller import ControlInputs
from framework.gait import Gait, load_gait
from framework.model import DeviceModel
from framework.signals import EstimatedState, SensorFrame
from plugins._kernels import assemble_small
from plugins.id_clf_qp import IdClfQp, IdClfQpForceEstimate, IdClfQpNoSensor
from tests.control.knee_qp import GAIT, make_knee_qp
from tests.control.states import stance_state, swing_state


@pytest.fixture(scope="module")
def gait() -> Gait:
    return load_gait(GAIT)


def _make(cls: type[IdClfQp], device: DeviceSpec, kernel: bool, **params: object) -> IdClfQp:
    ctrl = make_knee_qp(cls, device, kernel=False, **params)  # the numpy tick (qp_tick aside)
    ctrl._kernel = kernel
    return ctrl


def _states(device: DeviceSpec, gait: Gait, n: int, seed: int) -> list[EstimatedState]:
    rng = np.random.default_rng(seed)
    m = DeviceModel(device)
    return [stance_state(m, gait, rng.uniform(0.02, 0.98), rng, noise=0.3) if i % 2
            else swing_state(gait, rng.uniform(0.02, 0.98), rng, 0.4) for i in range(n)]


def _qp_bytes(c: IdClfQp) -> list[bytes]:
    return [a.tobytes() for a in (c._h, c._f, c._r, c._rv, c._a_eq, c._b_eq, c._lb, c._ub, c._a_in, c._b_in)]


@pytest.mark.parametrize(("cls", "params"), [
    (IdClfQp, {}),
    (IdClfQp, {"contact_point": "pivot", "torque_limit_scale": 0.3}),
    (IdClfQp, {"clf_mode": "cost"}),
    (IdClfQp, {"contact_point": "sole"}),
    (IdClfQpNoSensor, {}),
    (IdClfQpNoSensor, {"swing_socket": "pinned"}),
    (IdClfQpForceEstimate, {}),
], ids=["sensed", "sensed-pivot-saturated", "clf-cost", "sensed-sole", "no-sensor", "pinned-swing", "force-estimate"])
def test_kernel_assembly_equals_numpy_assembly(device: DeviceSpec, gait: Gait, cls: type[IdClfQp],
                                               params: dict[str, object], monkeypatch: pytest.MonkeyPatch) -> None:
    calls = [0]

    def counted(*args: object) -> None:
        calls[0] += 1
        assemble_small(*args)

    monkeypatch.setattr(id_clf_qp, "assemble_small", counted)
    new, old = _make(cls, device, True, **params), _make(cls, device, False, **params)
    n = 60
    for st in _states(device, gait, n, 31):
        inputs = ControlInputs(st.t_s, 1 / 166, st, SensorFrame(st.t_s, {}, None, None, None), {"ankle": 2.5})
        a, b = new.update(inputs), old.update(inputs)
        assert _qp_bytes(new) == _qp_bytes(old)
        assert np.float64(a.torque_nm["knee"]).tobytes() == np.float64(b.torque_nm["knee"]).tobytes()
        assert (a.qp_status, a.qp_iterations) == (b.qp_status, b.qp_iterations)
    assert calls[0] == n  # the kernel ran on every tick (sole, pivot, swing)
    assert len(assemble_small.signatures) == 1  # eager: nothing compiled on a tick


def test_a_one_ulp_change_is_seen(device: DeviceSpec, gait: Gait) -> None:
    """The comparison above can fail: the same tick with one input 1 ulp off differs."""
    st = _states(device, gait, 2, 4)[1]
    inputs = ControlInputs(st.t_s, 1 / 166, st, SensorFrame(st.t_s, {}, None, None, None), {"ankle": 2.5})
    a, b = _make(IdClfQp, device, True), _make(IdClfQp, device, True)
    a.update(inputs)
    nudged = ControlInputs(st.t_s, 1 / 166, st, SensorFrame(st.t_s, {}, None, None, None),
                           {"ankle": float(np.nextafter(2.5, 3.0))})
    b.update(nudged)
    assert a._b_eq.tobytes() != b._b_eq.tobytes()
