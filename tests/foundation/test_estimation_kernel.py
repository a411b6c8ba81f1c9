"""The estimator's compiled tick (framework/_estimation_kernel.est_tick, ``Estimator(compiled=True)``,
the default) against the Python tick it replaces (``compiled=False``): every field of every
EstimatedState bit for bit (-0.0 and NaN included), over synthetic walking with sensors
dropping out and coming back, every estimation option that changes the tick's logic, and the
frames of a recorded lockstep trial (docs/decisions/performance.md, "Controller, third step")."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

import framework.estimation as estimation
from framework import _estimation_kernel as kernel
from framework.config.device import DeviceSpec
from framework.config.estimation import EstimationConfig
from framework.config.loader import load_config, load_data_file
from framework.estimation import Estimator
from framework.loop import ControlLoop
from framework.signals import EstimatedState, Health, SensorFrame

ROOT = Path(__file__).resolve().parents[2]
GAIT = str(ROOT / "configs/gaits/normative.yaml")

CONFIGS = {
    "default": EstimationConfig(),
    "kinematic-stance": EstimationConfig(stance_pitch_source="kinematics"),
    "imu-phase-pitch": EstimationConfig(phase_pitch_source="imu"),
    "fixed-swing": EstimationConfig(adapt_swing_duration=False),
    "raw-contact": EstimationConfig(contact_signal="raw"),
    "no-pre-swing-guard": EstimationConfig(pre_swing_guard=False),
    "no-dwell-no-scuff": EstimationConfig(min_domain_s=0.0, scuff_max_fraction=0.0),
}


@pytest.fixture(scope="module")
def device() -> DeviceSpec:
    return load_data_file("devices", "ampro3", DeviceSpec, ROOT / "configs")


@pytest.fixture(scope="module")
def walking(device: DeviceSpec) -> list[SensorFrame]:
    """The controller bench's synthetic walking (normative kinematics, heel-to-toe insole
    load, socket load, noise), 5 strides at 166 Hz."""
    from bench.controller_tick import synthetic_frames
    from framework.config.subject import SubjectSpec

    subject = load_data_file("subjects", "subject1", SubjectSpec, ROOT / "configs")
    return synthetic_frames(device, subject, 166.0, 5)


def _fields(s: EstimatedState) -> list[object]:
    out: list[object] = []
    for f in dataclasses.fields(s):
        v = getattr(s, f.name)
        if isinstance(v, np.ndarray):
            out.append((v.dtype.str, v.shape, v.tobytes()))
        elif isinstance(v, float):
            out.append(np.float64(v).tobytes())  # -0.0 != 0.0, NaN == NaN
        else:
            out.append(v)
    return out


def _replay(frames: list[SensorFrame], device: DeviceSpec, config: EstimationConfig,
            gait: str | None = GAIT) -> tuple[int, int, Estimator]:
    """Both ticks over ``frames``; asserts every state equal; (stance ticks, invalid ticks)."""
    new = Estimator(device, gait, 166.0, config)
    old = Estimator(device, gait, 166.0, config, compiled=False)
    assert new.compiled and not old.compiled
    stance = invalid = 0
    for i, frame in enumerate(frames):
        a, b = new.update(frame), old.update(frame)
        assert _fields(a) == _fields(b), f"tick {i}"
        stance += a.in_contact
        invalid += not a.valid
    g, h = new.guard, old.guard
    assert (g.in_contact, g.t_switch_s, g.switches) == (h.in_contact, h.t_switch_s, h.switches)
    # the insole processor's outputs and map, read after the compiled tick ran its scan
    assert new.insole.summary == old.insole.summary
    assert (new.insole.raw_fz_n, new.insole.fz_n) == (old.insole.raw_fz_n, old.insole.fz_n)
    assert new.insole.smoothed_map_kpa().tobytes() == old.insole.smoothed_map_kpa().tobytes()
    return stance, invalid, new


def _degrade(frames: list[SensorFrame], seed: int) -> list[SensorFrame]:
    """Each sensor missing or unhealthy now and then (runs of 1-12 ticks), and a scan repeated
    (same sequence number), so every Python-side check and every held value is exercised."""
    rng = np.random.default_rng(seed)
    out = []
    drop = {"knee": 0, "ankle": 0, "insole": 0, "imu": 0, "load_cell": 0}
    kind = dict.fromkeys(drop, "none")
    prev: SensorFrame | None = None
    for frame in frames:
        for k in drop:
            if drop[k] == 0 and rng.random() < 0.02:
                drop[k] = int(rng.integers(1, 13))
                kind[k] = "none" if rng.random() < 0.5 else "stale"
        joints = dict(frame.joints)
        for name in ("knee", "ankle"):
            if drop[name]:
                if kind[name] == "none":
                    del joints[name]
                else:
                    js = joints[name]
                    joints[name] = dataclasses.replace(js, meta=dataclasses.replace(js.meta, health=Health.STALE))

        def maybe(name: str, value: object) -> object:
            if not drop[name] or value is None:
                return value
            if kind[name] == "none":
                return None
            return dataclasses.replace(value, meta=dataclasses.replace(value.meta, health=Health.FAULT))  # type: ignore[type-var]

        insole = frame.insole
        if prev is not None and prev.insole is not None and rng.random() < 0.03:
            insole = prev.insole  # a repeated scan: not counted twice
        new = SensorFrame(frame.t_s, joints, maybe("load_cell", frame.load_cell),  # type: ignore[arg-type]
                          maybe("insole", insole), maybe("imu", frame.imu))  # type: ignore[arg-type]
        out.append(new)
        prev = frame
        for k in drop:
            drop[k] = max(0, drop[k] - 1)
    return out


@pytest.mark.parametrize("name", list(CONFIGS))
def test_compiled_tick_agrees_on_synthetic_walking(device: DeviceSpec, walking: list[SensorFrame],
                                                   name: str) -> None:
    stance, invalid, est = _replay(walking, device, CONFIGS[name])
    assert 0.4 * len(walking) < stance < 0.8 * len(walking)  # both domains, several strides
    assert invalid == 0 and est.guard.switches >= 8


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_compiled_tick_agrees_with_sensors_dropping_out(device: DeviceSpec, walking: list[SensorFrame],
                                                        seed: int) -> None:
    frames = _degrade(walking, seed)
    stance, invalid, _ = _replay(frames, device, CONFIGS["default"])
    assert invalid > 50 and stance > 100  # the dropouts happened, and walking went on
    _replay(frames, device, CONFIGS["kinematic-stance"])


#: (insole load N, seconds) segments: a stance, the trailing toe 60 ms after lift-off, a scuff
#: (a 0.12 s contact, under 0.3 of the gait's stance), a load rising in pre-swing straight into
#: a landing, and a plain stance
LOADS = [(600.0, 0.8), (0.0, 0.06), (200.0, 0.09), (0.0, 0.25), (600.0, 0.12), (0.0, 0.2),
         (600.0, 0.8), (0.0, 0.06), (200.0, 0.1), (600.0, 0.7), (0.0, 0.5), (600.0, 0.8)]


def _loaded(frames: list[SensorFrame], device: DeviceSpec) -> list[SensorFrame]:
    """``frames`` with the insole replaced by the uniform loads of :data:`LOADS`."""
    from framework.insole import insole_layout

    layout = insole_layout(device.foot.insole)
    loads = [load for load, seconds in LOADS for _ in range(round(seconds * 166.0))]
    out = []
    for frame, load in zip(frames, loads, strict=False):
        cells = np.full(layout.n_cells, load / (layout.n_cells * layout.cell_area_m2) / 1000.0)
        assert frame.insole is not None
        out.append(dataclasses.replace(frame, insole=dataclasses.replace(frame.insole, cells_kpa=cells)))
    return out


@pytest.mark.parametrize("name", ["default", "raw-contact", "no-pre-swing-guard", "no-dwell-no-scuff"])
def test_compiled_tick_agrees_through_trailing_toe_and_scuffs(device: DeviceSpec, walking: list[SensorFrame],
                                                              name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    frames = _loaded(walking, device)
    trailing, scuffs = [0], [0]
    real = estimation.Estimator._trailing_toe
    real_switch = estimation.Estimator._on_switch

    def trailing_toe(self: Estimator, fz: float, t: float) -> bool:
        r = real(self, fz, t)
        trailing[0] += r
        return r

    def on_switch(self: Estimator, t: float, was_stance: bool) -> None:
        before = self._t_switch
        real_switch(self, t, was_stance)
        scuffs[0] += was_stance and self._t_switch != t and self._t_switch != before

    monkeypatch.setattr(estimation.Estimator, "_trailing_toe", trailing_toe)  # the Python tick's
    monkeypatch.setattr(estimation.Estimator, "_on_switch", on_switch)
    _replay(frames, device, CONFIGS[name])
    guarded = CONFIGS[name].pre_swing_guard
    assert (trailing[0] >= 5) is guarded  # the pre-swing guard ignored the trailing toe
    assert (scuffs[0] >= 1) is (CONFIGS[name].scuff_max_fraction > 0.0)


def test_compiled_tick_without_a_gait(device: DeviceSpec, walking: list[SensorFrame]) -> None:
    """No gait file: phase 0 and a NaN swing duration in both."""
    _, _, est = _replay(walking[:300], device, CONFIGS["default"], gait=None)
    s = est.update(walking[300])
    assert s.phase == 0.0 and math.isnan(s.non_stance_duration_s)


def test_reset_restarts_both_alike(device: DeviceSpec, walking: list[SensorFrame]) -> None:
    new = Estimator(device, GAIT, 166.0, EstimationConfig())
    old = Estimator(device, GAIT, 166.0, EstimationConfig(), compiled=False)
    for frame in walking[:400]:
        new.update(frame)
        old.update(frame)
    new.reset()
    old.reset()
    for frame in walking[400:700]:
        assert _fields(new.update(frame)) == _fields(old.update(frame))


def test_a_changed_constant_is_seen(device: DeviceSpec, walking: list[SensorFrame]) -> None:
    """The comparison can fail: one ulp on the shank length in the compiled state changes
    bits of the stance base on most stance ticks."""
    new = Estimator(device, GAIT, 166.0, EstimationConfig())
    old = Estimator(device, GAIT, 166.0, EstimationConfig(), compiled=False)
    new._es[kernel.C_LSH] = float(np.nextafter(new._es[kernel.C_LSH], math.inf))
    differ = stance = 0
    for frame in walking[:500]:
        a, b = new.update(frame), old.update(frame)
        stance += b.in_contact
        differ += b.in_contact and _fields(a) != _fields(b)
    assert stance > 100 and differ > 0.9 * stance


def test_fallback_when_the_trigonometry_differs(device: DeviceSpec, monkeypatch: pytest.MonkeyPatch) -> None:
    assert kernel.tick_agrees(seed=5)
    monkeypatch.setattr(estimation._scan_kernel, "TICK_AGREES", False)
    assert not Estimator(device, GAIT, 166.0, EstimationConfig()).compiled


def test_compiled_at_import_once(device: DeviceSpec, walking: list[SensorFrame]) -> None:
    assert len(kernel.est_tick.signatures) == 1
    # the estimator calls the compiled entry point, not the dispatcher
    assert Estimator(device, GAIT, 166.0, EstimationConfig())._est_tick is not kernel.est_tick
    est = Estimator(device, GAIT, 166.0, EstimationConfig())
    for frame in walking[:50]:
        est.update(frame)
    assert len(kernel.est_tick.signatures) == 1


def test_compiled_tick_agrees_on_a_recorded_trial(device: DeviceSpec) -> None:
    """The sensor frames of 1200 lockstep ticks of the rubber-floor trial (the simulated
    sensors: quantised encoders, insole, IMU, load cell), through both ticks."""
    config = load_config(ROOT / "configs/sim_rubber_floor.yaml", ["duration_s=9", "scheduler.realtime=false"])
    loop = ControlLoop.from_config(config, telemetry=False)
    frames: list[SensorFrame] = []
    real = loop.estimator.update

    def recording(frame: SensorFrame) -> EstimatedState:
        frames.append(frame)
        return real(frame)

    loop.estimator.update = recording  # type: ignore[method-assign]
    loop.services.start()
    loop.hal.start()
    try:
        i = 0
        while len(frames) < 1200 and loop.tick(i, i * loop.dt, 0.0):
            i += 1
    finally:
        loop.hal.stop()
        loop.services.stop()
    assert len(frames) == 1200
    stance, invalid, est = _replay(frames, device, config.estimation)
    assert 300 < stance < 1000 and invalid == 0 and est.guard.switches >= 6
