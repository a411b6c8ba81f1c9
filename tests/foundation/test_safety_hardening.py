"""Safety and config holes closed: a slew limit that binds, ramps after reset and
fallback switches, finite output, non-finite joint state faulted, drives disabled
when lost, edge-only events; no inf/NaN, typed staleness, meaningful limits, no
data file from a parent directory."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import pytest

from framework.config import ConfigError, load_config
from framework.config.models import HalConfig, SafetyConfig
from framework.safety import SafetyFlag, SafetyLayer
from framework.signals import JointCommand, JointState, SampleMeta, SensorFrame
from hal.interfaces import HardwareLayer
from hal.standin import BenchStand, StandJoint
from tests.conftest import CONFIGS

DEVICE = load_config(CONFIGS / "bench_stand.yaml").device
KNEE_LIMIT = DEVICE.joints.knee.torque_limit_nm
RATE_HZ = 166.0


def layer(**kwargs: float | str) -> SafetyLayer:
    return SafetyLayer(SafetyConfig(**kwargs), HalConfig(), DEVICE, ("knee", "ankle"), RATE_HZ,
                       frozenset({"joints"}))


def frame(t: float, knee_q: float = 0.5, knee_qd: float = 0.0) -> SensorFrame:
    meta = SampleMeta(t, t, 1)
    return SensorFrame(t, {"knee": JointState("knee", knee_q, knee_qd, 0.0, meta),
                           "ankle": JointState("ankle", 0.0, 0.0, 0.0, meta)}, None, None, None)


def run(safety: SafetyLayer, demand: float, ticks: int, t0: float = 0.0,
        extra: SafetyFlag = SafetyFlag.NONE) -> list[float]:
    out = []
    for i in range(ticks):
        t = t0 + i / RATE_HZ
        f = frame(t)
        torques, _enabled, _flags = safety.apply(t, {"knee": demand, "ankle": 0.0}, f, safety.check_inputs(f), extra)
        out.append(torques["knee"])
    return out


def test_default_slew_limit_binds_and_is_derived_from_the_device() -> None:
    safety = layer()
    rate = KNEE_LIMIT / SafetyConfig().torque_rise_time_s  # 96 N m in 50 ms
    torques = run(safety, KNEE_LIMIT, 20)
    assert torques[0] == pytest.approx(rate / RATE_HZ)  # one tick: 11.6 N m, not full torque
    ticks_to_full = next(i for i, tau in enumerate(torques) if tau >= KNEE_LIMIT - 1e-9) + 1
    assert ticks_to_full == math.ceil(SafetyConfig().torque_rise_time_s * RATE_HZ - 1e-9)


def test_torque_ramps_after_estop_reset() -> None:
    safety = layer()
    run(safety, KNEE_LIMIT, 20)
    safety.estop(1.0, "test", "tester")
    assert run(safety, KNEE_LIMIT, 3, t0=1.0) == [0.0, 0.0, 0.0]
    assert safety.reset(1.1, "tester")
    ramp_s = SafetyConfig().restart_ramp_s
    torques = run(safety, KNEE_LIMIT, int(ramp_s * RATE_HZ), t0=1.1)
    gentle_step = KNEE_LIMIT / ramp_s / RATE_HZ
    assert torques[0] == pytest.approx(gentle_step)
    half = len(torques) // 2
    assert torques[half] == pytest.approx((half + 1) * gentle_step) and torques[half] < 0.6 * KNEE_LIMIT
    after = run(safety, KNEE_LIMIT, 10, t0=1.1 + ramp_s)
    assert after[-1] == pytest.approx(KNEE_LIMIT)


def test_a_fallback_switch_slews_gently_in_both_directions() -> None:
    safety = layer()
    run(safety, 60.0, 20)
    switched = run(safety, 0.0, 5, t0=1.0, extra=SafetyFlag.FALLBACK)
    step = KNEE_LIMIT / SafetyConfig().restart_ramp_s / RATE_HZ
    assert switched[0] == pytest.approx(60.0 - step)
    assert switched[4] == pytest.approx(60.0 - 5 * step)


def test_output_is_finite_even_with_nan_velocity_under_estop_damping() -> None:
    safety = layer(estop_mode="damping")
    safety.estop(0.0, "test", "tester")
    f = frame(0.0, knee_qd=math.nan)
    status = safety.check_inputs(f)
    assert "joints" in status.faulted and "non-finite" in status.reasons["joints"]
    torques, enabled, flags = safety.apply(0.0, {"knee": 5.0, "ankle": 0.0}, f, status)
    assert all(math.isfinite(v) for v in torques.values()) and torques["knee"] == 0.0
    assert not enabled and flags & SafetyFlag.DRIVES_LOST
    f2 = frame(0.1, knee_q=math.inf)
    assert "joints" in safety.check_inputs(f2).faulted


def test_lost_drives_are_disabled_and_reenabled_on_recovery() -> None:
    stand = BenchStand(DEVICE)
    joints = {"knee": StandJoint("knee", stand, KNEE_LIMIT), "ankle": StandJoint("ankle", stand, 10.0)}
    hal = HardwareLayer(joints=joints)  # type: ignore[arg-type]
    hal.start()
    assert joints["knee"].enabled
    hal.write(JointCommand(0.0, {"knee": 5.0}, enabled=False))
    assert not joints["knee"].enabled and not joints["ankle"].enabled
    hal.write(JointCommand(0.01, {"knee": 5.0}, enabled=True))
    assert joints["knee"].enabled and stand.joints["knee"].torque == 5.0


def test_events_only_on_edges() -> None:
    safety = layer()
    for i in range(30):  # 30 ticks of lost joints: one event
        t = i / RATE_HZ
        f = SensorFrame(t, {}, None, None, None)
        safety.apply(t, {"knee": 1.0}, f, safety.check_inputs(f))
    kinds = [e.kind for e in safety.drain_events()]
    assert kinds.count("drives_lost") == 1 and kinds.count("stale_input") == 1


def _write(dir_: Path, text: str) -> Path:
    path = dir_ / "trial.yaml"
    path.write_text(text)
    return path


BASE = (CONFIGS / "bench_stand.yaml").read_text()


@pytest.mark.parametrize("override, needle", [
    ("safety.torque_rate_limit_nm_s=.inf", "torque_rate_limit_nm_s"),
    ("safety.estop_damping_nm_s_rad=.nan", "estop_damping_nm_s_rad"),
    ("hal.stale_after_s.imu=-1", "stale_after_s.imu"),
    ("hal.stale_after_s.imu=.inf", "stale_after_s.imu"),
    ("hal.stale_after_s.imuu=0.02", "imuu"),
    ("safety.joint_limit_margin_rad=0.45", "joint_limit_margin_rad"),
])
def test_config_holes_are_errors(override: str, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        load_config(CONFIGS / "bench_stand.yaml", [override])


def test_data_files_come_only_from_the_configs_dir_or_the_project(tmp_path: Path) -> None:
    # a device file planted two levels up must not be picked up
    planted = tmp_path / "configs" / "devices"
    planted.mkdir(parents=True)
    text = (CONFIGS / "devices" / "ampro3.yaml").read_text()
    (planted / "ampro3.yaml").write_text(text.replace("name: ampro3", "name: planted"))
    trial_dir = tmp_path / "a" / "b"
    trial_dir.mkdir(parents=True)
    config = load_config(_write(trial_dir, BASE))
    assert config.device.name != "planted"
    project = (CONFIGS / "devices" / "ampro3.yaml").resolve()
    assert config.data_files["device"]["path"] == str(project)
    assert len(config.data_files["device"]["sha256"]) == 64
    # the config's own directory wins over the project's configs/
    own = trial_dir / "devices"
    own.mkdir()
    shutil.copy(planted / "ampro3.yaml", own / "ampro3.yaml")
    assert load_config(_write(trial_dir, BASE)).device.name == "planted"


def test_a_controller_editing_the_frames_joints_cannot_take_a_joint_out_of_the_limit_guard() -> None:
    """The controllers run between check_inputs and apply with the same frame, whose joints are
    a plain dict: popping the knee or swapping in a state inside its range must not switch off
    the soft-limit guard for a knee that is beyond it (the guard acts on the checked states)."""
    q_max = layer().limits["knee"].position_max_rad
    beyond = q_max + 0.05
    reference = layer()
    f = frame(0.0, knee_q=beyond)
    want, _, want_flags = reference.apply(0.0, {"knee": 5.0, "ankle": 0.0}, f, reference.check_inputs(f))
    assert want_flags & SafetyFlag.JOINT_LIMIT and want["knee"] < 0.0  # restoring, not the asked +5
    meta = SampleMeta(0.0, 0.0, 1)
    for edit in ("pop", "replace"):
        safety = layer()
        f = frame(0.0, knee_q=beyond)
        checked = safety.check_inputs(f)
        if edit == "pop":  # what a buggy or hostile plugin could do with inputs.sensors.joints
            f.joints.pop("knee")
        else:
            f.joints["knee"] = JointState("knee", 0.5, 0.0, 0.0, meta)
        got, _, flags = safety.apply(0.0, {"knee": 5.0, "ankle": 0.0}, f, checked)
        assert flags & SafetyFlag.JOINT_LIMIT, edit
        assert got["knee"] == want["knee"], edit
