"""The device as URDF (checked with Pinocchio against the device file and the project's
own model) and the Foxglove 3D topics of a recorded simulated trial (link frames
against the model's forward kinematics, the GRF arrow at the CoP)."""

from __future__ import annotations

import json
import math
import subprocess
import uuid
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml
from mcap.reader import make_reader

from framework.config.device import DeviceSpec
from framework.model import DeviceModel, build_pinocchio_model
from framework.trial.foxglove import ARROW_M_PER_N, MIN_FORCE_N
from framework.trial.mcap_io import read_record
from framework.trial.model import RECORD_FILE
from tests.clinic.test_cli import PROSTHESIS, cli
from tests.trials.synthetic import REPO

DEVICE_FILE = REPO / "configs" / "devices" / "ampro3.yaml"


@pytest.fixture(scope="module")
def device() -> DeviceSpec:
    return DeviceSpec.model_validate(yaml.safe_load(DEVICE_FILE.read_text()))


@pytest.fixture(scope="module")
def urdf_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("urdf") / "ampro3.urdf"
    assert f"wrote {out}" in cli("model", "urdf", "ampro3", "--out", str(out)).stdout
    return out


def test_urdf_masses_and_inertias_match_the_device_file(urdf_path: Path, device: DeviceSpec) -> None:
    model = pin.buildModelFromUrdf(str(urdf_path), pin.JointModelFreeFlyer())
    raw = yaml.safe_load(DEVICE_FILE.read_text())["links"]
    by_joint = {"root_joint": "socket", "knee": "shank", "ankle": "foot"}
    for jid in range(1, model.njoints):
        link = raw[by_joint[model.names[jid]]]
        inertia = model.inertias[jid]
        assert inertia.mass == pytest.approx(link["mass_kg"], rel=1e-12)
        np.testing.assert_allclose(inertia.lever, [link["com_m"][0], 0.0, link["com_m"][1]],
                                   atol=1e-12)
        np.testing.assert_allclose(inertia.inertia, np.eye(3) * link["inertia_kgm2"], atol=1e-12)
    assert sum(i.mass for i in model.inertias) == pytest.approx(1.2 + 3.4 + 1.1)
    knee = model.joints[model.getJointId("knee")].idx_q
    assert model.lowerPositionLimit[knee] == device.joints.knee.position_min_rad
    assert model.upperPositionLimit[knee] == device.joints.knee.position_max_rad
    assert model.effortLimit[model.joints[model.getJointId("ankle")].idx_v] == pytest.approx(
        device.joints.ankle.torque_limit_nm)
    for frame in ("load_cell", "imu", "heel", "toe", "sole"):
        assert model.existFrame(frame)


def test_urdf_dynamics_equal_the_project_model(urdf_path: Path, device: DeviceSpec) -> None:
    urdf = pin.buildModelFromUrdf(str(urdf_path), pin.JointModelFreeFlyer())
    own, _ = build_pinocchio_model(device)
    ud, od = urdf.createData(), own.createData()
    rng = np.random.default_rng(3)
    for _ in range(10):
        knee, ankle = rng.uniform(0.0, 1.5), rng.uniform(-0.4, 0.3)
        x, z = rng.uniform(-1, 1), rng.uniform(0.5, 1.0)
        q_own = np.array([x, z, 0.0, knee, ankle])  # pitch 0: world and local base axes agree
        q_urdf = np.array([x, 0.0, z, 0.0, 0.0, 0.0, 1.0, knee, ankle])
        m_own = pin.crba(own, od, q_own)
        m_urdf = pin.crba(urdf, ud, q_urdf)
        rows = [0, 2, 4, 6, 7]  # vx, vz, wy of the free flyer; knee; ankle
        m_urdf = np.triu(m_urdf) + np.triu(m_urdf, 1).T
        m_own = np.triu(m_own) + np.triu(m_own, 1).T
        np.testing.assert_allclose(m_urdf[np.ix_(rows, rows)], m_own, atol=1e-12)
        pin.framesForwardKinematics(urdf, ud, q_urdf)
        pin.framesForwardKinematics(own, od, q_own)
        for frame in ("sole", "toe", "imu"):
            np.testing.assert_allclose(ud.oMf[urdf.getFrameId(frame)].translation,
                                       od.oMf[own.getFrameId(frame)].translation, atol=1e-12)


def _compose(transforms: list[dict], child: str) -> pin.SE3:
    by_child = {t["child_frame_id"]: t for t in transforms}
    pose = pin.SE3.Identity()
    chain = []
    while child in by_child:
        chain.append(by_child[child])
        child = by_child[child]["parent_frame_id"]
    assert child == "world"
    for t in reversed(chain):
        r = t["rotation"]
        quat = pin.Quaternion(r["w"], r["x"], r["y"], r["z"])
        tr = t["translation"]
        pose = pose * pin.SE3(quat.matrix(), np.array([tr["x"], tr["y"], tr["z"]]))
    return pose


def test_recorded_trial_replays_in_3d(tmp_path: Path, device: DeviceSpec, urdf_path: Path) -> None:
    trials = tmp_path / "trials"
    out = subprocess.run([*PROSTHESIS, "run", "configs/sim_rubber_floor.yaml", "--duration", "4",
                          "--record", str(trials), "--set", f"telemetry.name=fx{uuid.uuid4().hex[:8]}"],
                         capture_output=True, text=True, cwd=REPO, timeout=300, check=True).stdout
    trial_dir = Path(out.splitlines()[0].split("=", 1)[1])
    ticks = read_record(trial_dir / RECORD_FILE).ticks
    by_time = {}
    tf, grf, description, schemas = [], [], [], {}
    with (trial_dir / RECORD_FILE).open("rb") as f:
        reader = make_reader(f)
        attachments = list(reader.iter_attachments())
        for schema, channel, message in reader.iter_messages(topics=["/tf", "/grf", "/robot_description"]):
            schemas[channel.topic] = schema.name
            body = json.loads(message.data)
            {"/tf": tf, "/grf": grf, "/robot_description": description}[channel.topic].append(
                (message.log_time, body))
    assert schemas == {"/tf": "foxglove.FrameTransforms", "/grf": "foxglove.SceneUpdate",
                       "/robot_description": "std_msgs/msg/String"}
    assert description[0][1]["data"] == urdf_path.read_text()
    assert [a.name for a in attachments] == ["robot_description.urdf"]
    assert 4.0 * 50 - 2 <= len(tf) <= 4.0 * 50 + 2 and len(grf) == len(tf)  # 50 Hz of 4 s
    # log times of ticks (the recorder's rule), to find each message's tick
    t0 = int(ticks["wall_ns"][0]) - round(float(ticks["t_s"][0]) * 1e9)
    for i in range(len(ticks)):
        by_time[t0 + round(float(ticks["t_s"][i]) * 1e9)] = i
    model = DeviceModel(device)
    arrows = 0
    for (log_time, msg), (_, scene) in zip(tf, grf, strict=True):
        tick = ticks[by_time[log_time]]
        q = np.array(tick["q"], dtype=float)
        model.forward_kinematics(q)
        foot = _compose(msg["transforms"], "foot")
        ax, az, _ = model.pose("ankle")
        np.testing.assert_allclose(foot.translation[[0, 2]], [ax, az], atol=1e-9)
        sole_x, sole_z, sole_pitch = model.pose("sole")
        (entity,) = scene["entities"]
        force = np.nan_to_num(np.array(tick["est_ground"][:2], dtype=float))
        if np.hypot(*force) < MIN_FORCE_N:
            assert entity["arrows"] == []
            continue
        arrows += 1
        (arrow,) = entity["arrows"]
        cop = float(tick["insole_cop_m"][0])
        expect = np.array([sole_x, sole_z]) + cop * np.array([math.cos(sole_pitch), -math.sin(sole_pitch)])
        p = arrow["pose"]["position"]
        np.testing.assert_allclose([p["x"], p["z"]], expect, atol=1e-9)
        r = arrow["pose"]["orientation"]
        direction = pin.Quaternion(r["w"], r["x"], r["y"], r["z"]).matrix() @ np.array([1.0, 0, 0])
        np.testing.assert_allclose(direction[[0, 2]], force / np.hypot(*force), atol=1e-9)
        assert arrow["shaft_length"] + arrow["head_length"] == pytest.approx(
            np.hypot(*force) * ARROW_M_PER_N)
    assert arrows > len(tf) // 4  # the foot is loaded in stance
