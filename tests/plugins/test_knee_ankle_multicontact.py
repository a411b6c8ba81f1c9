"""knee_ankle_id_clf_qp on the optimiser's multi-contact gait (issue 15 item 2, fourth session).

The gait is measured against the normative fit and not adopted by the criterion written before
the runs (docs/decisions/knee-ankle.md, "Fourth session"): the shipped configs keep the
normative gait, and the multi-contact gait stays one override away
(``--set gait=optimized_subject1_multicontact``). These tests pin both: the configs' choice,
and that the override really drives the two-joint QP with the multi-contact curves (the real
loop in lockstep, simulated rubber floor, seed 1).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from framework.config.loader import load_config
from framework.gait import load_gait
from framework.signals import Domain
from plugins.knee_ankle_id_clf_qp import ContactDomain, HeelToeGuard, KneeAnkleIdClfQpConfig
from tests.plugins.test_knee_ankle_walking import run

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
TERRAINS = ("rubber_floor", "track", "grass", "sidewalk")
MULTICONTACT = "optimized_subject1_multicontact"


@pytest.mark.parametrize("terrain", TERRAINS)
def test_configs_keep_the_normative_gait(terrain: str) -> None:
    config = load_config(CONFIGS / f"sim_knee_ankle_{terrain}.yaml")
    assert Path(config.gait).name == "normative.yaml"
    assert config.controllers.slots["ankle"].type == "knee_ankle_id_clf_qp"


@pytest.mark.slow
def test_multicontact_gait_drives_the_two_joint_qp() -> None:
    record, events, steps, _dt = run([f"gait={MULTICONTACT}"], 8.0)
    assert not [e for e in events if e["kind"] in ("fall", "fallback")]
    assert len(record) >= int(7.9 * 166) and steps >= 8  # ran the whole 8 s
    multicontact = load_gait(CONFIGS / "gaits" / f"{MULTICONTACT}.yaml")
    normative = load_gait(CONFIGS / "gaits" / "normative.yaml")
    # ticks in a stance sub-domain of the two-joint QP (not its fallback pair)
    qp = (record["contact_domain"] > 0) & (record["fallback_active"].max(axis=1) == 0)
    assert qp.sum() > 500
    assert {1, 3} <= set(record["contact_domain"][qp].tolist())
    for j, joint in enumerate(("knee", "ankle")):
        desired = record["desired_rad"][qp, j]
        mc = np.array([multicontact.desired(Domain.STANCE, joint, float(p))[0] for p in record["phase"][qp]])
        norm = np.array([normative.desired(Domain.STANCE, joint, float(p))[0] for p in record["phase"][qp]])
        # the outputs are the multi-contact curves at the recorded phase, not the normative ones
        assert np.max(np.abs(desired - mc)) < 1e-9
        assert np.max(np.abs(desired - norm)) > 0.05


def flat_guard() -> tuple[HeelToeGuard, float]:
    """A guard in flat foot since t = 0.1 s (heel strike at 0, forefoot loaded from 0.1 s)."""
    guard = HeelToeGuard(on_n=20.0, off_n=10.0, min_dwell_s=0.03, min_flat_s=0.1)
    assert guard.update(True, 300.0, 0.0, 0.0) == ContactDomain.HEEL
    assert guard.update(True, 300.0, 200.0, 0.1) == ContactDomain.FLAT
    return guard, 0.1


def test_heel_rise_takes_a_loaded_flat_foot_to_toe_roll_after_min_flat() -> None:
    guard, t0 = flat_guard()
    # heel and forefoot loaded: without the heel rise flat foot holds however long
    assert guard.update(True, 300.0, 300.0, t0 + 0.5) == ContactDomain.FLAT
    guard, t0 = flat_guard()
    # with it, not before min_flat_s of flat foot (the forefoot's landing)
    assert guard.update(True, 300.0, 300.0, t0 + 0.05, heel_rise=True) == ContactDomain.FLAT
    assert guard.update(True, 300.0, 300.0, t0 + 0.11, heel_rise=True) == ContactDomain.TOE
    # forward only: the heel still loaded does not bring flat foot back
    assert guard.update(True, 300.0, 300.0, t0 + 0.3) == ContactDomain.TOE
    assert guard.switches == 3  # touch-down (heel), foot flat, toe roll


def test_heel_rise_needs_the_forefoot_loaded() -> None:
    guard, t0 = flat_guard()
    assert guard.update(True, 300.0, 5.0, t0 + 0.2, heel_rise=True) == ContactDomain.FLAT
    assert guard.update(True, 300.0, 300.0, t0 + 0.25, heel_rise=True) == ContactDomain.TOE


def test_heel_rise_is_off_by_default() -> None:
    assert KneeAnkleIdClfQpConfig().barrier_heel_rise is False
    config = load_config(CONFIGS / "sim_knee_ankle_grass.yaml")
    assert "barrier_heel_rise" not in config.controllers.slots["ankle"].params
