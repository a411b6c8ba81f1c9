"""The ID-CLF-QP's estimator input, compiled: ``InsoleProcessor``'s per-scan work in one numba
call (framework/_estimation_kernel.py) gives the numpy code's bits in every output, over
random scans (negative cells, both zeros, NaN cells, repeated sequence numbers, windows of 1
to 40, past the exact re-summation every 1000 scans) and over a whole estimator run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from framework import _estimation_kernel as kernel
from framework.config.device import DeviceSpec
from framework.config.estimation import EstimationConfig
from framework.estimation import Estimator, InsoleProcessor
from framework.signals import EstimatedState, Health, InsoleFrame, SampleMeta

ROOT = Path(__file__).resolve().parents[2]
GAIT = str(ROOT / "configs/gaits/normative.yaml")


def _outputs(p: InsoleProcessor) -> bytes:
    return np.array([p.raw_fz_n, p.fz_n, p.my_nm, p.cop_x_m, p.cop_y_m]).tobytes()


def _frame(cells: np.ndarray, seq: int) -> InsoleFrame:
    return InsoleFrame(cells, 0.0, 0.0, 0.0, 0.0, SampleMeta(0.01 * seq, 0.01 * seq, seq, Health.OK))


@pytest.mark.parametrize(("window", "sigma"), [(1, 1.0), (5, 1.5), (40, 0.0)])
def test_compiled_scan_equals_numpy_scan(device: DeviceSpec, window: int, sigma: float) -> None:
    new = InsoleProcessor(device, sigma, window)
    old = InsoleProcessor(device, sigma, window, compiled=False)
    assert new.compiled and not old.compiled
    rng = np.random.default_rng(window)
    n = new.n_cells
    for seq in range(1100):  # past the exact re-summation at 1000 scans
        cells = rng.normal(30.0, 60.0, n) * (rng.uniform() < 0.8)  # unloaded scans too (-0.0 and 0.0)
        cells[rng.integers(n)] = -0.0
        if seq % 97 == 5:
            cells[rng.integers(n)] = np.nan
        frame = _frame(cells, seq - (seq % 13 == 0))  # some sequence numbers repeat
        new.ingest(frame)
        old.ingest(frame)
        assert _outputs(new) == _outputs(old), seq
        assert new._cells.tobytes() == old._cells.tobytes() and new._parts.tobytes() == old._parts.tobytes()
    assert new.smoothed_map_kpa().tobytes() == old.smoothed_map_kpa().tobytes()
    new.reset()
    old.reset()
    assert _outputs(new) == _outputs(old) and new.smoothed_map_kpa().tobytes() == old.smoothed_map_kpa().tobytes()


def test_a_wrong_clip_is_seen() -> None:
    """The import-time check catches a kernel that clips -0.0 to -0.0 (np.maximum gives +0.0)."""
    assert kernel.agrees(seed=5)
    real = kernel.scan

    def keeps_negative_zero(cells: np.ndarray, ring: np.ndarray, parts: np.ndarray, weights: np.ndarray,
                            st: np.ndarray) -> None:
        real(cells, ring, parts, weights, st)
        head = (int(st[kernel.HEAD]) - 1) % ring.shape[0]
        ring[head][cells == 0.0] = cells[cells == 0.0]  # the signed zero back

    try:
        kernel.scan = keeps_negative_zero  # type: ignore[assignment]
        assert not kernel.agrees(seed=5)
    finally:
        kernel.scan = real


def test_wrong_cell_count_is_refused(device: DeviceSpec) -> None:
    proc = InsoleProcessor(device, 1.0, 3)
    with pytest.raises(ValueError, match="insole frame has 7 cells"):
        proc.ingest(_frame(np.zeros(7), 1))


def test_estimator_states_equal_bit_for_bit(device: DeviceSpec) -> None:
    """The whole estimator on a walk-like insole load (heel to toe, lift-off, swing)."""
    ests = [Estimator(device, GAIT, 166.0, EstimationConfig()) for _ in range(2)]
    ests[1].insole.compiled = False
    rng = np.random.default_rng(9)
    from framework.signals import ImuSample, JointState, SensorFrame, Wrench

    n = ests[0].insole.n_cells
    x = np.linspace(-1.0, 1.0, n)
    stance_ticks = 0
    for i in range(600):
        t = i / 166.0
        s = (t / 1.1) % 1.0
        meta = SampleMeta(t, t, i, Health.OK)
        load = 400.0 * np.sin(np.pi * s / 0.6) if s < 0.6 else 0.0
        cells = load * np.exp(-((x - (2 * s / 0.6 - 1)) ** 2) / 0.1) / 20.0 + rng.normal(0, 0.3, n)
        joints = {"knee": JointState("knee", 0.3 * np.sin(6 * t), 1.8 * np.cos(6 * t), 0.0, meta),
                  "ankle": JointState("ankle", 0.1 * np.sin(6 * t), 0.6 * np.cos(6 * t), 0.0, meta)}
        pitch = 0.2 * np.sin(6 * t)
        imu = ImuSample(np.array([np.cos(pitch / 2), 0.0, np.sin(pitch / 2), 0.0]), np.array([0.0, 1.2, 0.0]),
                        np.zeros(3), meta)
        frame = SensorFrame(t, joints, Wrench(10.0, 0.0, -load, 0.0, 1.0, 0.0, meta),
                            InsoleFrame(cells, 0.0, 0.0, 0.0, 0.0, meta), imu)
        a, b = (e.update(frame) for e in ests)
        for name in EstimatedState.__slots__:
            va, vb = getattr(a, name), getattr(b, name)
            if isinstance(va, (np.ndarray, float)):
                assert np.asarray(va).tobytes() == np.asarray(vb).tobytes(), (i, name)
            else:
                assert va == vb, (i, name)
        stance_ticks += a.in_contact
    assert 100 < stance_ticks < 500  # both domains
