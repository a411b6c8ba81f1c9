"""Static stance on each terrain: cell forces carry the load, summaries agree,
stiffer ground sinks less."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from framework.config.device import DeviceSpec
from framework.config.subject import SubjectSpec
from framework.insole import insole_layout
from framework.signals import SampleMeta
from hal.sim.devices import insole_frame
from hal.sim.human import StandingHuman
from hal.sim.world import SimWorld
from tests.sim.conftest import hold_joints, make_world

TERRAINS = ["rubber_floor", "track", "grass", "sidewalk", "sand", "slope_up_5", "uneven", "low_friction"]
DT = 1.0 / 166.0


def settle(world: SimWorld, seconds: float) -> None:
    t = 0.0
    for _ in range(int(seconds / DT)):
        hold_joints(world)
        t += DT
        world.advance(t)


@pytest.fixture(scope="module")
def settled(device: DeviceSpec, subject: SubjectSpec) -> dict[str, SimWorld]:
    worlds = {}
    for terrain in TERRAINS:
        world = make_world(device, subject, terrain=terrain, human={"type": "standing"},
                           sensors={"ideal": True})
        settle(world, 3.0 if terrain == "sand" else 1.5)
        worlds[terrain] = world
    return worlds


@pytest.mark.slow
@pytest.mark.parametrize("terrain", TERRAINS)
def test_cell_forces_carry_the_load(settled: dict[str, SimWorld], terrain: str) -> None:
    world = settled[terrain]
    truth = world.truth_now()
    assert isinstance(world.human, StandingHuman)
    load = world.human.applied_load_n(world.t) + world.plant.mass_kg * 9.81
    cells_n = float(np.sum(truth["cells_kpa"]) * 1e3 * world.layout.cell_area_m2)
    slope = math.radians(world.terrain.slope_deg)
    # The normal cell forces carry the load's component along the surface normal.
    assert cells_n == pytest.approx(load * math.cos(slope), rel=0.01)
    assert truth["ground"][1] == pytest.approx(load, rel=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("terrain", ["rubber_floor", "grass", "sidewalk", "sand"])
def test_pressure_map_fz_my_cop_agree(settled: dict[str, SimWorld], device: DeviceSpec, terrain: str) -> None:
    world = settled[terrain]
    truth = world.truth_now()
    layout = insole_layout(device.foot.insole)
    frame = insole_frame(np.asarray(truth["cells_kpa"]), layout, 1e9, SampleMeta(0.0, 0.0, 0))
    assert frame.fz_n == pytest.approx(truth["ground"][1], rel=0.01)
    assert frame.my_nm == pytest.approx(frame.fz_n * frame.cop_x_m, rel=1e-9)
    assert frame.cop_x_m == pytest.approx(truth["cop_x_m"], abs=2e-3)
    # The ground moment about the ankle (about +y) from the insole's sum in the foot frame,
    # rotated by the foot pitch, plus the shear's lever h (the part an insole cannot see).
    h = device.foot.ankle_height_m
    pitch = world.plant.foot_pose()[2]
    c, s = math.cos(pitch), math.sin(pitch)
    expected = -c * frame.my_nm + s * h * frame.fz_n - c * h * truth["ground"][0]
    assert truth["ground"][2] == pytest.approx(expected, abs=0.02 * abs(expected) + 0.5)
    assert layout.x_m.min() < frame.cop_x_m < layout.x_m.max()


@pytest.mark.slow
def test_presets_order_by_softness(settled: dict[str, SimWorld]) -> None:
    sink = {name: settled[name].truth_now()["sinkage_m"] for name in ("sand", "grass", "sidewalk")}
    assert sink["sand"] > sink["grass"] > sink["sidewalk"] > 0.0
    assert sink["sand"] > 0.02  # Bekker sand under one body weight sinks centimetres
    assert sink["sidewalk"] < 0.004  # on concrete only the shoe gives


def write_terrain(root: Path, name: str, stiffness: float) -> None:
    (root / "terrains").mkdir(exist_ok=True)
    (root / "terrains" / f"{name}.yaml").write_text(
        f"name: {name}\nstiffness: {stiffness}\nexponent: 1.0\nfriction: 0.8\n")


@pytest.mark.slow
def test_stiffer_terrain_sinks_less(device: DeviceSpec, subject: SubjectSpec, tmp_path: Path) -> None:
    # User terrains by YAML (smooth, so only stiffness differs), resolved from the run's directory.
    from framework.config.sim import SimConfig
    from hal.sim.world import SimWorld

    heights: list[float] = []
    sinks: list[float] = []
    for k in (5e7, 2e8, 1e9, 1e10):
        write_terrain(tmp_path, f"k{int(k)}", k)
        sim = SimConfig(terrain=f"k{int(k)}", human={"type": "standing"}, sensors={"ideal": True},
                        model_perturbation=0.0)
        world = SimWorld(device, subject, sim, tmp_path)
        settle(world, 1.5)
        sinks.append(float(world.truth_now()["sinkage_m"]))
        heights.append(float(world.plant.q[1]))
    assert sinks == sorted(sinks, reverse=True) and len(set(sinks)) == 4
    assert heights == sorted(heights) and heights[-1] - heights[0] > 0.0008  # the shoe in series caps it
