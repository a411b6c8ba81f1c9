"""The controller tick's objects on this branch's paths (docs/decisions/performance.md,
"Controller, fifth step"): the estimator's insole input taken as it is when it is the usual
array and through ``asarray`` otherwise, with the same states either way; the estimator's
``update`` is the compiled tick itself and ``compiled=False`` still runs the Python tick."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from framework.config.device import DeviceSpec
from framework.config.estimation import EstimationConfig
from framework.config.loader import load_data_file
from framework.estimation import Estimator
from framework.signals import EstimatedState, InsoleFrame, SensorFrame

ROOT = Path(__file__).resolve().parents[2]
GAIT = str(ROOT / "configs/gaits/normative.yaml")


@pytest.fixture(scope="module")
def device() -> DeviceSpec:
    return load_data_file("devices", "ampro3", DeviceSpec, ROOT / "configs")


@pytest.fixture(scope="module")
def walking(device: DeviceSpec) -> list[SensorFrame]:
    from bench.controller_tick import synthetic_frames
    from framework.config.subject import SubjectSpec

    subject = load_data_file("subjects", "subject1", SubjectSpec, ROOT / "configs")
    return synthetic_frames(device, subject, 166.0, 2)


def _bits(s: EstimatedState) -> list[object]:
    out: list[object] = []
    for f in dataclasses.fields(s):
        v = getattr(s, f.name)
        out.append((v.dtype.str, v.shape, v.tobytes()) if isinstance(v, np.ndarray)
                   else np.float64(v).tobytes() if isinstance(v, float) else v)
    return out


def _with_cells(frame: SensorFrame, cells: object) -> SensorFrame:
    assert frame.insole is not None
    return dataclasses.replace(frame, insole=dataclasses.replace(frame.insole, cells_kpa=cells))


KINDS = {
    "float32": lambda c: c.astype(np.float32),
    "strided view": lambda c: np.repeat(c, 2)[::2],
    "list": lambda c: c.tolist(),
    "big-endian": lambda c: c.astype(">f8"),
    "read-only": lambda c: np.frombuffer(c.tobytes()),
    "column of a 2-D array": lambda c: np.stack([c, c], axis=1)[:, 0],
    "subclass": lambda c: c.view(_Sub),
}


class _Sub(np.ndarray):
    pass


@pytest.mark.parametrize("kind", list(KINDS))
@pytest.mark.parametrize("compiled", [True, False])
def test_cells_of_any_array_kind_give_the_same_states(device: DeviceSpec, walking: list[SensorFrame],
                                                      kind: str, compiled: bool) -> None:
    usual = Estimator(device, GAIT, 166.0, EstimationConfig(), compiled=compiled)
    other = Estimator(device, GAIT, 166.0, EstimationConfig(), compiled=compiled)
    converted = Estimator(device, GAIT, 166.0, EstimationConfig(), compiled=compiled)
    assert usual.compiled is compiled
    for i, frame in enumerate(walking):
        assert frame.insole is not None
        cells = frame.insole.cells_kpa
        a = usual.update(frame)
        alt = KINDS[kind](cells)
        b = other.update(_with_cells(frame, alt))
        if kind == "float32":  # another value: the same as passing its float64 conversion
            assert _bits(b) == _bits(converted.update(_with_cells(frame, alt.astype(np.float64)))), f"tick {i}"
        else:
            assert _bits(a) == _bits(b), f"tick {i}"
    assert usual.insole.summary == other.insole.summary or kind == "float32"


@pytest.mark.parametrize("compiled", [True, False])
def test_wrong_cell_counts_are_named_errors(device: DeviceSpec, walking: list[SensorFrame], compiled: bool) -> None:
    est = Estimator(device, GAIT, 166.0, EstimationConfig(), compiled=compiled)
    n = est.insole.n_cells
    for bad in (np.zeros(n - 1), np.zeros(n + 1), np.zeros((n, 1)), np.zeros((1, n)), np.float64(1.0)):
        with pytest.raises(ValueError, match=f"layout has {n}"):
            est.update(_with_cells(walking[3], bad))


def test_repeated_scan_is_not_counted_twice(device: DeviceSpec, walking: list[SensorFrame]) -> None:
    est = Estimator(device, GAIT, 166.0, EstimationConfig())
    frame = walking[40]
    assert frame.insole is not None and isinstance(frame.insole, InsoleFrame)
    assert est.insole.scan_input(frame.insole) is frame.insole.cells_kpa  # the usual array, as it is
    assert est.insole.scan_input(frame.insole) is None  # the same sequence number
    for i, kind in enumerate(KINDS):  # the others: a C-contiguous float64 ndarray with the same values
        cells = KINDS[kind](frame.insole.cells_kpa)
        ins = dataclasses.replace(frame.insole, cells_kpa=cells, meta=dataclasses.replace(frame.insole.meta, seq=-10 - i))
        got = est.insole.scan_input(ins)
        assert got is not None and got.dtype == np.float64 and got.flags.c_contiguous and got.shape == (est.insole.n_cells,)
        assert np.array_equal(got, np.asarray(cells, dtype=float)), kind


def test_update_is_the_compiled_tick(device: DeviceSpec, walking: list[SensorFrame]) -> None:
    new = Estimator(device, GAIT, 166.0, EstimationConfig())
    old = Estimator(device, GAIT, 166.0, EstimationConfig())
    old.compiled = False  # switched after construction (as the benches do): the Python tick
    calls: list[int] = []
    kernel = new._est_tick
    new._est_tick = lambda *a: (calls.append(1), kernel(*a))[1]
    for frame in walking[:200]:
        assert _bits(new.update(frame)) == _bits(old.update(frame))
    assert len(calls) == 200
