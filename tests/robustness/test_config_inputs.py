"""Generated bad config files and command datagrams: a clear, named error or a valid
result, never another exception (a traceback instead of a message, or a hole that
lets a limit lose its meaning)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from framework.config.errors import ConfigError
from framework.config.loader import load_config
from framework.telemetry.mailbox import MailboxError, parse_command
from hal.drivers.insole_udp import InsoleUdpConfig
from tests.conftest import CONFIGS

BOUNDED = settings(max_examples=25, deadline=None, derandomize=True, database=None,
                   suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
pytestmark = pytest.mark.filterwarnings("ignore::hypothesis.errors.HypothesisWarning")

BASE = yaml.safe_load((CONFIGS / "emulated_rubber_floor.yaml").read_text())
wild = st.one_of(st.none(), st.booleans(), st.integers(-2**64, 2**64), st.floats(),
                 st.text(max_size=20), st.sampled_from([".inf", "-.inf", ".nan", "1e400", "", "0.0.0.0"]),
                 st.lists(st.integers(), max_size=3), st.dictionaries(st.text(max_size=5), st.integers(),
                                                                     max_size=2))
#: dotted paths into the run config, known and invented
paths = st.sampled_from([
    "safety.torque_rate_limit_nm_s", "safety.estop_damping_nm_s_rad", "safety.estop_mode",
    "scheduler.rate_hz", "scheduler.rt", "hal.stale_after_s", "hal.stale_after_s.insole",
    "hal.stale_after_s.imu_typo", "hal.mode", "hal.devices", "hal.faults", "device", "duration_s",
    "sim.seed", "sim.terrain", "controllers.knee.type", "controllers.knee.fallback",
    "telemetry.name", "safety.joint_limit_margin_rad", "unknown_section.x"])


def _set(tree: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    out = json.loads(json.dumps(tree))
    node = out
    parts = dotted.split(".")
    for part in parts[:-1]:
        if not isinstance(node.get(part), dict):
            node[part] = {}
        node = node[part]
    node[parts[-1]] = value
    return out


def _finite_everywhere(value: Any) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(_finite_everywhere(v) for v in value.values())
    if isinstance(value, list | tuple):
        return all(_finite_everywhere(v) for v in value)
    return True


@BOUNDED
@given(edits=st.lists(st.tuples(paths, wild), min_size=1, max_size=3))
def test_mutated_config_files(tmp_path: Path, edits: list[tuple[str, Any]]) -> None:
    tree = BASE
    for dotted, value in edits:
        tree = _set(tree, dotted, value)
    path = tmp_path / "mutated.yaml"
    path.write_text(yaml.safe_dump(tree))
    try:
        config = load_config(path, check_plugins=False)
    except ConfigError as exc:
        assert str(exc).strip()  # names what is wrong
        return
    # what loads keeps every safety number meaningful
    assert _finite_everywhere(config.safety.model_dump())
    assert config.scheduler.rate_hz > 0


@BOUNDED
@given(text=st.text(max_size=300))
def test_random_yaml_text(tmp_path: Path, text: str) -> None:
    path = tmp_path / "random.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError):
        load_config(path, check_plugins=False)


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(raw=st.one_of(st.binary(max_size=600), st.integers(1, 5000).map(lambda n: b"{" * n),
                     st.integers(1, 6000).map(lambda n: b'{"cmd":"mark","x":' + b"9" * n + b"}")))
def test_command_datagrams_parse_or_name_the_error(raw: bytes) -> None:
    try:
        parse_command(raw)
    except MailboxError as exc:
        assert str(exc)


def test_the_hardware_config_binds_the_insole_network_not_every_interface() -> None:
    config = load_config(CONFIGS / "hardware_ampro3.yaml", check_plugins=False)
    params = dict(config.hal.devices["insole"].params)
    insole = InsoleUdpConfig.model_validate(params)
    assert insole.host != "0.0.0.0" and insole.sender is not None and insole.sender != insole.host
    assert insole.hmac_key_file and not insole.hmac_key_env
    text = (CONFIGS / "hardware_ampro3.yaml").read_text()
    assert "0.0.0.0" not in text.split("insole:")[1].split("controllers:")[0].replace("Never 0.0.0.0", "")
