"""Protocol rows that vary the gait or claim both joints (issue 15 item 4).

A controller entry may walk its own gait (``gait:``), replace the ankle slot (``ankle:``), or
claim both joints (``claims: both``): it then takes the ankle slot, runs first, and the knee
slot stands by (``knee:``), as in configs/sim_knee_ankle_*.yaml. No trial runs here: the job
configs are built and loaded (both validation phases) and the slots are built for real.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml

from framework.config.errors import ConfigError
from framework.config.loader import load_config
from framework.manager import ControllerManager
from framework.registry import default_registry
from framework.trial.executors import EvaluationError, job_config_data, trial_fingerprint
from framework.trial.protocol import TrialJob, expand, load_protocol, unique_jobs
from tests.conftest import REPO

FUTURE = REPO / "configs/protocols/future_work.yaml"


def _protocol_file(tmp_path: Path, controllers: dict[str, Any], base_knee: bool = False) -> Path:
    base: dict[str, Any] = {"device": "ampro3", "hal": {"mode": "sim"}, "gait": "normative",
                            "controllers": {"ankle": {"type": "ankle_setpoint_pd"}}}
    if base_knee:
        base["controllers"]["knee"] = {"type": "id_clf_qp", "fallback": {"type": "pd"}}
    data = {"name": "t", "base": base, "seeds": [0], "controllers": controllers,
            "shared_gains": {"epsilon": 0.025},
            "tables": [{"name": "a", "terrains": ["rubber_floor"], "subjects": ["subject1"],
                        "controllers": list(controllers)}]}
    path = tmp_path / "protocol.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _loaded(tmp_path: Path, protocol_path: Path, controller: str) -> Any:
    protocol = load_protocol(protocol_path)
    data = job_config_data(protocol, TrialJob("rubber_floor", "subject1", controller, 0), "t")
    out = tmp_path / f"{controller}.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return load_config(out)


@pytest.mark.parametrize(("entry", "words"), [
    ({"type": "knee_ankle_id_clf_qp", "claims": "both", "ankle": {"type": "ankle_setpoint_pd"},
      "knee": {"type": "id_clf_qp"}}, ["claims both joints", "drop 'ankle'"]),
    ({"type": "id_clf_qp", "knee": {"type": "pd"}}, ["only for a claims: both controller"]),
    ({"type": "id_clf_qp", "gait": " "}, ["gait must name a gait file"]),
    ({"type": "id_clf_qp", "claims": "hip"}, ["claims"]),
    ({"type": "knee_ankle_id_clf_qp", "claims": "both"}, ["no knee controller stands by"]),
])
def test_bad_controller_entries_are_refused_with_the_reason(tmp_path: Path, entry: dict[str, Any],
                                                            words: list[str]) -> None:
    path = _protocol_file(tmp_path, {"row": entry})
    with pytest.raises(ConfigError) as err:
        load_protocol(path)
    text = str(err.value)
    assert str(path) in text and "controllers" in text
    for word in words:
        assert word in text


@pytest.mark.parametrize(("entry", "words"), [
    ({"type": "id_clf_qp", "claims": "both", "knee": {"type": "pd"}}, ["marked claims: both", "one joint"]),
    ({"type": "knee_ankle_id_clf_qp"}, ["commands both joints", "claims: both"]),
    ({"type": "id_clf_qp", "gait": "no_such_gait"}, ["no gaits file named 'no_such_gait'"]),
])
def test_entries_that_contradict_the_plugin_fail_before_any_trial(tmp_path: Path, entry: dict[str, Any],
                                                                  words: list[str]) -> None:
    protocol = load_protocol(_protocol_file(tmp_path, {"row": entry}))
    with pytest.raises(EvaluationError) as err:
        job_config_data(protocol, TrialJob("rubber_floor", "subject1", "row", 0), "check")
    for word in words:
        assert word in str(err.value)


def test_a_row_gait_override_reaches_the_trial_config(tmp_path: Path) -> None:
    normative = _loaded(tmp_path, FUTURE, "id_clf_qp")
    optimised = _loaded(tmp_path, FUTURE, "id_clf_qp_optimized")
    assert Path(str(normative.gait)).name == "normative.yaml"
    assert Path(str(optimised.gait)).name == "optimized_subject1.yaml"
    # the rest of the trial is the same controller pair with the same gains
    for cfg in (normative, optimised):
        knee, ankle = cfg.controllers.slots["knee"], cfg.controllers.slots["ankle"]
        assert (knee.type, ankle.type) == ("id_clf_qp", "ankle_setpoint_pd")
        assert knee.params["epsilon"] == 0.025
    protocol = load_protocol(FUTURE)
    a = TrialJob("rubber_floor", "subject1", "id_clf_qp", 0)
    b = TrialJob("rubber_floor", "subject1", "id_clf_qp_optimized", 0)
    assert trial_fingerprint(protocol, a) != trial_fingerprint(protocol, b)


def test_the_multicontact_row_walks_its_gait_with_the_default_ankle(tmp_path: Path) -> None:
    """The multi-contact optimum has a loading response, so its row keeps the base's ankle
    (the default quasi-stiffness law), unlike the flat-foot row's previous ankle."""
    multi = _loaded(tmp_path, FUTURE, "id_clf_qp_multicontact")
    flat = _loaded(tmp_path, FUTURE, "id_clf_qp_optimized")
    assert Path(str(multi.gait)).name == "optimized_subject1_multicontact.yaml"
    assert multi.controllers.slots["ankle"].params == {}
    assert flat.controllers.slots["ankle"].params["stance_law"] == "bandwidth"
    manager = ControllerManager(multi, default_registry())
    assert manager.slots["ankle"].candidates["ankle_setpoint_pd"].commanded_joints() == ("ankle",)


def test_a_both_joint_row_takes_the_ankle_slot_and_the_knee_stands_by(tmp_path: Path) -> None:
    config = _loaded(tmp_path, FUTURE, "knee_ankle_id_clf_qp")
    slots = config.controllers.slots
    assert config.controllers.order == ["ankle", "knee"]
    assert slots["ankle"].type == "knee_ankle_id_clf_qp"
    assert slots["ankle"].fallback is not None and slots["ankle"].fallback.type == "ankle_setpoint_pd"
    assert slots["knee"].type == "id_clf_qp"
    assert slots["knee"].fallback is not None and slots["knee"].fallback.type == "pd"
    # the protocol's shared gains reach both QPs (identical gains across controllers)
    assert slots["ankle"].params["epsilon"] == slots["knee"].params["epsilon"] == 0.025
    # the slots build for real: no double claim of a joint, the knee slot is the standby
    manager = ControllerManager(config, default_registry())
    ankle = manager.slots["ankle"].candidates["knee_ankle_id_clf_qp"]
    assert set(ankle.commanded_joints()) == {"knee", "ankle"}
    assert manager.slots["knee"].candidates["id_clf_qp"].commanded_joints() == ("knee",)


def test_a_both_joint_row_may_use_the_base_knee_slot_and_a_knee_row_its_own_ankle(tmp_path: Path) -> None:
    path = _protocol_file(tmp_path, {
        "both": {"type": "knee_ankle_id_clf_qp", "claims": "both"},
        "knee_row": {"type": "id_clf_qp", "ankle": {"type": "ankle_setpoint_pd",
                                                     "fallback": {"type": "ankle_setpoint_pd"}}}},
        base_knee=True)
    both = _loaded(tmp_path, path, "both")
    assert both.controllers.slots["knee"].type == "id_clf_qp"
    assert both.controllers.slots["knee"].fallback is not None
    assert both.controllers.slots["knee"].fallback.type == "pd"
    knee_row = _loaded(tmp_path, path, "knee_row")
    ankle = knee_row.controllers.slots["ankle"]
    assert ankle.fallback is not None and ankle.fallback.type == "ankle_setpoint_pd"


def test_future_work_protocol_plan() -> None:
    protocol = load_protocol(FUTURE)
    cells = expand(protocol)
    named = [j for jobs in cells.values() for j in jobs]
    distinct = {trial_fingerprint(protocol, j) for j in unique_jobs(cells)}
    # table A 4 terrains x 3 gaits x 3 seeds, table B 4 terrains x 2 controllers x 3 seeds
    # (the knee QP with the normative gait is in both and runs once); table C (biped human,
    # rubber floor): 2 controllers x 3 seeds, the optimised-gait row with the scripted human
    # already in table A
    assert len(named) == 36 + 24 + 6
    assert len(distinct) == 36 + 12 + 3
    assert protocol.shared_gains["epsilon"] == 0.025 and protocol.seeds == [0, 1, 2]
