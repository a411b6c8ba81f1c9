"""Sensor models: seeds, rates, delays, quantisation, saturation, frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from framework.config.device import DeviceSpec
from framework.config.models import RunConfig
from framework.config.subject import SubjectSpec
from framework.services import ServiceSet
from hal.sim import open_sim
from hal.sim.human import StandingHuman
from hal.sim.world import SimWorld
from tests.sim.conftest import CONFIGS, hold_joints, make_world

DT = 1.0 / 166.0


def readings(world: SimWorld, ticks: int) -> list[np.ndarray]:
    out = []
    t = 0.0
    for _ in range(ticks):
        hold_joints(world)
        parts = [np.array(world.joint_reading("knee")), world.load_cell_reading()[1],
                 world.insole_reading()[2], *world.imu_reading()[2:]]
        out.append(np.concatenate([np.ravel(p) for p in parts]))
        t += DT
        world.advance(t)
    return out


def test_same_seed_identical_different_seed_differs(device: DeviceSpec, subject: SubjectSpec) -> None:
    a = readings(make_world(device, subject, seed=3), 60)
    b = readings(make_world(device, subject, seed=3), 60)
    c = readings(make_world(device, subject, seed=4), 60)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    differences = [float(np.abs(x - y).max()) for x, y in zip(a, c, strict=True)]
    assert min(differences) > 0.0


def test_encoder_quantised_to_one_count(device: DeviceSpec, subject: SubjectSpec) -> None:
    world = make_world(device, subject, human={"type": "pinned", "params": {"knee_rad": 0.3}})
    world.advance(0.01)
    _, position, _, _ = world.joint_reading("knee")
    spec = device.joints.knee
    step = 2 * math.pi / (spec.encoder_counts_per_rev * spec.gear_ratio)
    counts = position / step
    assert counts == pytest.approx(round(counts), abs=1e-6)
    assert abs(position - world.plant.q[3]) <= step / 2 + 1e-12


def test_insole_scan_rate_and_delay(device: DeviceSpec, subject: SubjectSpec) -> None:
    world = make_world(device, subject, human={"type": "standing"})
    seqs, samples = [], []
    t = 0.0
    for _ in range(200):
        t += 0.001
        world.advance(t)
        seq, t_sample, _ = world.insole_reading()
        seqs.append(seq)
        samples.append((t, t_sample))
    scans = len(set(seqs))
    assert scans == pytest.approx(0.2 * 200, abs=2)  # 200 Hz over 0.2 s
    ages = [now - ts for now, ts in samples]
    assert min(ages) >= 0.005 - 1e-9  # never younger than the 5 ms delay
    assert max(ages) <= 0.005 + 0.005 + 0.001 + 1e-9  # delay + one scan period + one read step


def test_imu_rate_and_gravity(device: DeviceSpec, subject: SubjectSpec) -> None:
    world = make_world(device, subject, human={"type": "pinned"}, sensors={"ideal": True})
    seen = set()
    t = 0.0
    for _ in range(100):
        t += 0.001
        world.advance(t)
        seq, t_sample, quat, _gyro, accel = world.imu_reading()
        seen.add(seq)
        assert world.t - t_sample < 1.0 / 750.0 + 1e-9
    assert len(seen) == pytest.approx(75, abs=2)
    # Hanging still from the pinned socket: the accelerometer reads +g up, pitch 0.
    assert accel[2] == pytest.approx(9.81, abs=0.05)
    assert quat[0] == pytest.approx(1.0, abs=1e-3)


def test_load_cell_reads_the_socket_wrench_in_sensor_frame(device: DeviceSpec, subject: SubjectSpec) -> None:
    world = make_world(device, subject, human={"type": "standing"}, sensors={"ideal": True})
    t = 0.0
    for _ in range(200):
        hold_joints(world)
        t += DT
        world.advance(t)
    _, values = world.load_cell_reading()
    assert isinstance(world.human, StandingHuman)
    load = world.human.applied_load_n(t)
    assert values[2] == pytest.approx(-load, rel=0.01)  # the human pushes down on the prosthesis
    assert abs(values[0]) < 0.05 * load


def test_load_cell_saturates_at_full_scale(device: DeviceSpec, subject: SubjectSpec) -> None:
    from framework.config.sim import LoadCellModelConfig
    from hal.sim.sensors import LoadCellModel

    model = LoadCellModel(LoadCellModelConfig(), device.load_cell, False, np.random.default_rng(0))
    out = model.sample(0.0, np.array([0.0, -9000.0, 0.0]), 0.0)
    assert out[2] == pytest.approx(-5000.0)
    assert model.saturated


def test_noisy_insole_unloaded_reads_near_zero(device: DeviceSpec, subject: SubjectSpec) -> None:
    world = make_world(device, subject, human={"type": "pinned"})
    t = 0.0
    for _ in range(40):
        t += DT
        world.advance(t)
    _, _, cells = world.insole_reading()
    total_n = float(cells.sum() * 1e3 * world.layout.cell_area_m2)
    assert 0.0 <= total_n < 15.0  # noise floor only, well under a contact threshold
    lsb = device.foot.insole.full_scale_kpa / (2**10 - 1)
    assert np.allclose(cells / lsb, np.round(cells / lsb))


def test_sim_hal_devices_report_on_the_world_clock() -> None:
    from framework.config.loader import load_config

    config: RunConfig = load_config(CONFIGS / "sim_rubber_floor.yaml", check_plugins=False)
    services = ServiceSet()
    hal = open_sim(config, services)
    assert services.names == ["sim"]
    services.start()
    hal.start()
    frame = hal.read(0.0)
    assert set(frame.joints) == {"knee", "ankle"}
    assert frame.insole is not None and frame.imu is not None and frame.load_cell is not None
    assert frame.insole.meta.t_sample_s <= -0.005 + 1e-9
    assert frame.insole.fz_n > 100.0  # the trial starts in stance
    services.step(1.0 / 166.0)
    frame2 = hal.read(1.0 / 166.0)
    assert frame2.joints["knee"].meta.t_sample_s == pytest.approx(1.0 / 166.0)
    source, truth = services.truth() or ("", None)
    assert source == "sim" and truth is not None
    assert truth.q.shape == (5,) and truth.socket_wrench.shape == (3,) and np.all(np.isfinite(truth.q))
    hal.stop()
    services.stop()
