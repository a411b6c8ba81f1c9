"""The scripted human and fall detection."""

from __future__ import annotations

import numpy as np
import pytest

from framework.config.device import DeviceSpec
from framework.config.subject import SubjectSpec
from framework.normative import normative_angle as angle_rad
from framework.normative import vertical_grf_shape
from hal.sim.human import HumanConfigError, human_names
from hal.sim.walker import ScriptedHuman
from hal.sim.world import SimWorld
from tests.sim.conftest import make_world

DT = 1.0 / 166.0


def test_normative_key_points() -> None:
    knee = np.degrees(angle_rad("knee", np.linspace(0.0, 1.0, 1001)))
    assert knee[0] == pytest.approx(6.6, abs=1.5)
    assert knee.max() == pytest.approx(65.0, abs=1.5)
    assert 0.68 < np.argmax(knee) / 1000 < 0.74
    shape = [vertical_grf_shape(u) for u in np.linspace(0, 1, 101)]
    assert max(shape) == pytest.approx(1.16, abs=0.04)
    assert shape[50] == pytest.approx(0.75, abs=0.01)
    assert shape[0] == 0.0 and shape[-1] == 0.0


def test_unknown_human_named_in_error(device: DeviceSpec, subject: SubjectSpec) -> None:
    with pytest.raises(HumanConfigError, match=r"no plugin named 'zombie' in prosthesis.sim_humans.*scripted"):
        make_world(device, subject, human={"type": "zombie"})
    with pytest.raises(HumanConfigError, match="stance_fraction"):
        make_world(device, subject, human={"type": "scripted", "params": {"stance_fraction": 2.0}})
    assert {"scripted", "standing", "pinned"} <= set(human_names())


def walk_ideal(world: SimWorld, seconds: float) -> np.ndarray:
    """An 'ideal knee': stiff joint PD on the normative angles at the human's own phase."""
    assert isinstance(world.human, ScriptedHuman)
    t = 0.0
    forces = []
    for _ in range(int(seconds / DT)):
        s = world.human.phase(t)
        for name, index in (("knee", 3), ("ankle", 4)):
            target = float(angle_rad(name, s))
            q, qd = world.plant.q[index], world.plant.qd[index]
            world.set_joint_torque(name, 400.0 * (target - q) - 15.0 * qd)
        t += DT
        world.advance(t)
        forces.append(world.truth_now()["ground"][1])
    return np.array(forces)


@pytest.mark.slow
def test_ideal_knee_sees_normal_ground_forces(device: DeviceSpec, subject: SubjectSpec) -> None:
    world = make_world(device, subject, terrain="rubber_floor")
    forces = walk_ideal(world, 8.0)
    body_weight = subject.mass_kg * 9.81
    events = world.drain_events()
    strikes = [e for e in events if e[0] == "foot_strike"]
    assert not any(kind == "fall" for kind, _ in events)
    assert len(strikes) >= 5  # about one per 1.43 s stride
    # Stance peaks near 1.1-1.2 BW (allow heel-strike transients), no swing scuffing.
    assert 1.05 * body_weight < np.percentile(forces, 99) < 1.5 * body_weight
    x_per_s = world.plant.q[0] / 8.0
    assert x_per_s == pytest.approx(subject.walking_speed_m_s, rel=0.15)


def test_knee_driven_into_flexion_in_stance_is_a_fall(device: DeviceSpec, subject: SubjectSpec) -> None:
    world = make_world(device, subject, terrain="rubber_floor")
    t = 0.0
    events = []
    for _ in range(int(3.0 / DT)):
        world.set_joint_torque("knee", 60.0)  # a runaway flexion torque under load
        t += DT
        world.advance(t)
        events += world.drain_events()
        if world.fallen:
            break
    falls = [detail for kind, detail in events if kind == "fall"]
    assert len(falls) == 1
    # sustained (collapse_s): by then the person has unloaded the buckling knee, and the
    # fall may show as the lost support that follows
    assert any(w in falls[0] for w in ("knee collapse", "socket drop", "lost ground contact"))


def test_lost_contact_in_stance_is_a_fall(device: DeviceSpec, subject: SubjectSpec) -> None:
    # Hold the knee flexed in a crouch so the foot hangs above ground while the human is in stance.
    world = make_world(device, subject, terrain="rubber_floor", fall={"knee_collapse_rad": 3.0,
                                                                       "socket_drop_m": 1.0})
    world.plant.q[1] += 0.3  # lift the prosthesis clear of the ground
    t = 0.0
    events = []
    for _ in range(int(1.0 / DT)):
        world.set_joint_torque("knee", 300.0 * (1.2 - world.plant.q[3]))
        t += DT
        world.advance(t)
        events += world.drain_events()
    kinds = [kind for kind, _ in events]
    assert "fall" in kinds
    assert any("lost ground contact" in d for k, d in events if k == "fall")


def _human_response(world: SimWorld, excess_rad: float, s: float = 0.1) -> tuple[float, float, float]:
    """Socket wrench (fz, my) the human applies after 0.3 s of stance from phase ``s`` with the
    knee ``excess_rad`` above its plan and the foot fully loaded; and the unloaded fraction."""
    human = world.human
    assert isinstance(human, ScriptedHuman)
    t0 = human.t_start + s * human.durations[0]
    grid = np.arange(len(human.knee_plan))
    q = world.plant.q.copy()
    out = np.zeros(3)
    for k in range(61):
        t = t0 + k * 0.005
        phase = human.phase(t)
        q[3] = float(np.interp(phase * (len(grid) - 1), grid, human.knee_plan)) + excess_rad
        human.wrench(t, q, np.zeros(5), 500.0, out)
    return float(out[1]), float(out[2]), human.unload_fraction


def test_human_unloads_and_extends_the_hip_when_the_knee_flexes_beyond_its_plan(
        device: DeviceSpec, subject: SubjectSpec) -> None:
    world = make_world(device, subject, terrain="rubber_floor")
    fz_ok, my_ok, unload_ok = _human_response(world, 0.05)  # within the tolerance: no response
    world = make_world(device, subject, terrain="rubber_floor")
    fz_bad, my_bad, unload_bad = _human_response(world, 0.35)
    assert unload_ok == 0.0 and unload_bad > 0.3
    assert fz_bad > fz_ok + 100.0  # less body weight pushed down on the prosthesis
    assert my_bad > my_ok + 50.0   # hip extension moment pushes the knee back
    off = make_world(device, subject, terrain="rubber_floor", human={"type": "scripted",
                                                                      "params": {"adaptation": {"enabled": False}}})
    fz_off, my_off, unload_off = _human_response(off, 0.35)
    assert unload_off == 0.0 and fz_off == pytest.approx(fz_ok, abs=60.0)
    assert my_off < my_bad - 50.0  # no hip feedback either


def test_a_brief_knee_buckle_is_not_a_fall_a_sustained_one_is(device: DeviceSpec, subject: SubjectSpec) -> None:
    for hold_s, fell in ((0.1, False), (0.6, True)):
        world = make_world(device, subject, terrain="rubber_floor", fall={"knee_collapse_rad": 0.2,
                                                                           "collapse_s": 0.25})
        t, events = 0.0, []
        for _ in range(int(1.2 / DT)):
            flex = t < hold_s
            world.set_joint_torque("knee", 300.0 * ((0.5 if flex else 0.1) - world.plant.q[3]))
            t += DT
            world.advance(t)
            events += world.drain_events()
        assert any(kind == "fall" for kind, _ in events) == fell, (hold_s, events)
