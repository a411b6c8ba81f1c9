"""Controllers load by name from YAML through load_config + the registry, and swap."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from framework.config.errors import ConfigError
from framework.config.loader import load_config
from framework.controller import ControlInputs
from framework.gait import load_gait
from framework.manager import ControllerManager
from framework.model import DeviceModel
from framework.registry import CONTROLLERS, default_registry
from framework.signals import SensorFrame
from plugins.ankle_setpoint_pd import AnkleSetpointPD
from plugins.id_clf_qp import IdClfQp, IdClfQpForceEstimate, IdClfQpNoSensor
from plugins.trajectory_pd import TrajectoryPD
from tests.control.states import stance_state

ROOT = Path(__file__).resolve().parents[2]

CONFIG = """
device: {root}/configs/devices/ampro3.yaml
subject: {root}/configs/subjects/subject1.yaml
gait: {root}/configs/gaits/normative.yaml
controllers:
  ankle:
    type: ankle_setpoint_pd
    params: {{kp_stance_nm_rad: 200.0}}
  knee:
    type: id_clf_qp
    params: {{epsilon: 0.15, backend: daqp_native}}
    fallback: {{type: pd}}
    alternatives:
      - {{type: id_clf_qp_no_sensor, params: {{swing_socket: pinned}}}}
      - {{type: id_clf_qp_force_estimate}}
      - {{type: pd, params: {{kp_stance_nm_rad: 120.0}}}}
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "run.yaml"
    path.write_text(text.format(root=ROOT))
    return path


def test_registry_knows_every_control_plugin() -> None:
    reg = default_registry()
    expected = {"id_clf_qp": IdClfQp, "id_clf_qp_no_sensor": IdClfQpNoSensor,
                "id_clf_qp_force_estimate": IdClfQpForceEstimate, "pd": TrajectoryPD,
                "ankle_setpoint_pd": AnkleSetpointPD}
    for name, cls in expected.items():
        assert reg.load(CONTROLLERS, name) is cls


def test_load_from_yaml_run_and_swap(tmp_path: Path) -> None:
    config = load_config(_write(tmp_path, CONFIG))
    manager = ControllerManager(config, default_registry())
    assert manager.controller_names()["knee"][:2] == ["id_clf_qp", "id_clf_qp_no_sensor"]
    gait = load_gait(ROOT / "configs/gaits/normative.yaml")
    state = stance_state(DeviceModel(config.device), gait, 0.4, np.random.default_rng(0))
    manager.activate(state)
    base = ControlInputs(0.0, 1 / 166, state, SensorFrame(0.0, {}, None, None, None), {})
    decision = manager.update(base, frozenset())
    assert not decision.fallback_slots, decision.outputs
    assert decision.outputs["knee"].qp_status.name == "SOLVED"
    assert np.isfinite(decision.torques["knee"]) and np.isfinite(decision.torques["ankle"])
    first = decision.torques["knee"]
    assert manager.request_swap("knee", "id_clf_qp_no_sensor", "test") is None
    manager.apply_pending(0.006, state)
    decision = manager.update(base, frozenset())
    assert manager.slots["knee"].active_name == "id_clf_qp_no_sensor"
    assert decision.outputs["knee"].qp_status.name == "SOLVED"
    assert manager.request_swap("knee", "pd", "test") is None
    manager.apply_pending(0.012, state)
    later = manager.update(base, frozenset())
    assert manager.slots["knee"].active_name == "pd"
    assert np.isfinite(later.torques["knee"]) and later.torques["knee"] != first


def test_bad_params_are_named(tmp_path: Path) -> None:
    bad = CONFIG.replace("epsilon: 0.15", "epsilon: 3.0").replace("kp_stance_nm_rad: 200.0", "kp: 1")
    with pytest.raises(ConfigError) as err:
        load_config(_write(tmp_path, bad))
    text = str(err.value)
    assert "controllers.knee.params.epsilon" in text
    assert "controllers.ankle.params.kp" in text


def test_unknown_backend_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match=r"no_such_solver.*known: .*daqp_native.*quadprog"):
        IdClfQp.from_params({"backend": "no_such_solver"}, "knee")
