"""Config loading: every failure class gives one clear message (file, field
path, line, reason) and exit status 2; nothing starts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from framework.config import ConfigError, load_config
from framework.config.loader import apply_overrides, run_config_schema
from tests.conftest import CONFIGS

GOOD = """\
device: ampro3
subject: subject1
hal:
  mode: standin
controllers:
  knee:
    type: joint_pd
    params: {kp_nm_rad: 40.0}
  ankle:
    type: zero_torque
scheduler:
  rate_hz: 500
"""


def write(tmp_path: Path, text: str) -> Path:
    # Inside configs/ so bare names (ampro3, subject1) resolve like a user's file would.
    path = tmp_path / "run.yaml"
    path.write_text(text)
    return path


@pytest.fixture
def cfg_dir(tmp_path: Path) -> Path:
    (tmp_path / "devices").symlink_to(CONFIGS / "devices")
    (tmp_path / "subjects").symlink_to(CONFIGS / "subjects")
    return tmp_path


def test_good_config_loads_with_references_resolved(cfg_dir: Path) -> None:
    config = load_config(write(cfg_dir, GOOD))
    assert config.device.name == "ampro3"
    assert config.subject.mass_kg == 62.0
    assert config.controllers.slots["knee"].params == {"kp_nm_rad": 40.0}
    assert config.scheduler.rate_hz == 500
    assert config.controllers.order == ["ankle", "knee"]


def test_override_sets_nested_values(cfg_dir: Path) -> None:
    config = load_config(write(cfg_dir, GOOD), ["scheduler.rate_hz=1000", "controllers.knee.params.kp_nm_rad=12.5"])
    assert config.scheduler.rate_hz == 1000
    assert config.controllers.slots["knee"].params["kp_nm_rad"] == 12.5


def test_override_below_scalar_is_an_error() -> None:
    with pytest.raises(ConfigError) as err:
        apply_overrides({"scheduler": {"rate_hz": 5}}, ["scheduler.rate_hz.x=1"])
    assert "scheduler.rate_hz" in err.value.message and "--set" in err.value.message


CASES = [
    ("yaml_syntax", GOOD.replace("  mode: standin", "  mode: [standin"), "YAML syntax error", 5),
    ("unknown_key", GOOD + "colour: blue\n", "colour: unknown key", 13),
    ("wrong_type", GOOD.replace("rate_hz: 500", "rate_hz: fast"), "scheduler.rate_hz", 12),
    ("out_of_range", GOOD.replace("rate_hz: 500", "rate_hz: 1"), "greater than or equal to 10", 12),
    ("missing_required", GOOD.replace("subject: subject1\n", ""), "subject: Field required", None),
    ("unknown_plugin", GOOD.replace("type: zero_torque", "type: warp_drive"), "no plugin named 'warp_drive'", 10),
    ("bad_plugin_param", GOOD.replace("kp_nm_rad: 40.0", "kp_nm_rad: -3"), "controllers.knee.params.kp_nm_rad", 8),
    ("unknown_plugin_param", GOOD.replace("kp_nm_rad: 40.0", "kp: 40.0"), "controllers.knee.params.kp: unknown key", 8),
    ("missing_reference", GOOD.replace("device: ampro3", "device: ampro9"), "no device file named 'ampro9'", 1),
    ("bad_mode", GOOD.replace("mode: standin", "mode: quantum"), "hal.mode", 4),
]


@pytest.mark.parametrize(("name", "text", "expected", "line"), CASES, ids=[c[0] for c in CASES])
def test_each_failure_class_names_file_path_line_reason(cfg_dir: Path, name: str, text: str,
                                                        expected: str, line: int | None) -> None:
    path = write(cfg_dir, text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    message = err.value.message
    assert str(path) in message
    assert expected in message
    if line is not None:
        assert f"{path}:{line}:" in message, message


def test_error_inside_referenced_device_file_names_that_file(cfg_dir: Path) -> None:
    device = (CONFIGS / "devices" / "ampro3.yaml").read_text().replace("gear_ratio: 120.0", "gear_ratio: -1")
    (cfg_dir / "mydevice.yaml").write_text(device)
    path = write(cfg_dir, GOOD.replace("device: ampro3", "device: mydevice.yaml"))
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert "mydevice.yaml" in err.value.message
    assert "joints.knee.gear_ratio" in err.value.message


def test_cli_exit_status_2_and_message_on_stderr(cfg_dir: Path) -> None:
    path = write(cfg_dir, GOOD + "colour: blue\n")
    proc = subprocess.run([sys.executable, "-m", "framework", "run", str(path), "--duration", "1"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "colour: unknown key" in proc.stderr
    assert proc.stdout == ""  # nothing started, no summary


def test_cli_validate_ok_and_schema_export(cfg_dir: Path) -> None:
    path = write(cfg_dir, GOOD)
    proc = subprocess.run([sys.executable, "-m", "framework", "validate", str(path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "ok" in proc.stdout
    schema = run_config_schema()
    assert schema["additionalProperties"] is False
    assert {"device", "subject", "controllers", "hal", "scheduler", "sim", "dashboard", "recording"} <= set(
        schema["properties"])
    proc = subprocess.run([sys.executable, "-m", "framework", "schema"], capture_output=True, text=True, timeout=120)
    assert json.loads(proc.stdout)["title"] == "RunConfig"


def test_shipped_configs_validate() -> None:
    for path in sorted(CONFIGS.glob("*.yaml")):
        load_config(path)
