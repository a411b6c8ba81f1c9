"""Blinded randomised studies: the plan (balanced, seeded), a whole study run in
simulation as a user runs it, codes only in every record, the database and the study
file until unblinding, and the unblinded report with its paired tests."""

from __future__ import annotations

import json
import re
import uuid
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from framework.clinic.study import (
    ALLOCATION_FILE,
    StudyError,
    load_study,
    make_plan,
    read_study,
    record_rating,
    synthetic_rating,
)
from framework.trial.mcap_io import read_record
from framework.trial.model import RECORD_FILE
from tests.clinic.test_cli import cli
from tests.trials.synthetic import REPO

STUDY = REPO / "configs" / "studies" / "blinded_abc.yaml"
NAMES = ("id_clf_qp", "id_clf_qp_no_sensor", "pd")


def test_plan_is_balanced_and_seeded() -> None:
    spec = load_study(STUDY)
    plan = make_plan(spec)
    assert sorted(plan.codes) == ["A", "B", "C"]
    assert sorted(c.type for c in plan.codes.values()) == sorted(NAMES)
    assert len(plan.blocks) == spec.rounds * 3 == 6
    for r in range(1, spec.rounds + 1):  # every controller once per round
        assert sorted(code for rr, code in plan.blocks if rr == r) == ["A", "B", "C"]
    assert make_plan(spec) == plan
    others = [make_plan(spec.model_copy(update={"seed": s})) for s in range(1, 30)]
    assert any(o.blocks != plan.blocks for o in others)
    assert any(o.codes != plan.codes for o in others)
    # over many seeds each controller takes each code about equally often (no bias)
    counts = Counter((code, spec_.type) for o in (make_plan(spec.model_copy(update={"seed": s}))
                                                  for s in range(300))
                     for code, spec_ in o.codes.items())
    assert all(70 <= n <= 130 for n in counts.values()) and len(counts) == 9


def test_synthetic_rating_follows_the_declared_model() -> None:
    data = load_study(STUDY).model_dump()
    data["simulated_subject"] = {"rating_seed": 1, "noise_sd": 0.0, "rmse_worst_rad": 0.3}
    spec = type(load_study(STUDY)).model_validate(data)
    comfort = spec.ratings[0]
    assert synthetic_rating(spec, comfort, 1, 0.0, fell=False) == 10.0
    assert synthetic_rating(spec, comfort, 1, 0.15, fell=False) == round(10 - 9 * 0.5)
    assert synthetic_rating(spec, comfort, 1, 0.9, fell=False) == 1.0
    assert synthetic_rating(spec, comfort, 1, 0.01, fell=True) == 1.0


def _strings(value: Any) -> str:
    return json.dumps(value)


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("study") / "abc"
    result = cli("study", "run", str(STUDY), "--out", str(out))
    assert "6 blocks, codes A, B, C (blinded)" in result.stdout
    for name in NAMES:
        assert not re.search(rf"(?<![A-Za-z0-9_]){name}(?![A-Za-z0-9_])", result.stdout)
    return out


def test_records_database_and_study_file_show_codes_only(study_dir: Path) -> None:
    state = read_study(study_dir)
    assert state["status"] == "blinded" and len(state["blocks"]) == 6
    public = [study_dir / "study.json"]
    trial_dirs = sorted(p for p in (study_dir / "trials").iterdir() if p.is_dir())
    assert len(trial_dirs) == 6
    texts = [p.read_text() for p in public] + [(d / "trial.json").read_text() for d in trial_dirs]
    for d in trial_dirs:
        data = read_record(d / RECORD_FILE)
        assert len(data.ticks) > 100  # a trial may end early in a fall: it is still recorded
        texts.append(_strings(data.metadata) + _strings(data.events) + _strings(data.schemas))
    rows = json.loads(cli("trials", "list", "--json", "--dir", str(study_dir / "trials")).stdout)
    texts.append(_strings(rows))
    listing = cli("trials", "list", "--dir", str(study_dir / "trials")).stdout
    texts.append(listing)
    for text in texts:
        for name in NAMES:  # whole names: "pd" inside "ankle_setpoint_pd" is another one
            assert not re.search(rf"(?<![A-Za-z0-9_]){name}(?![A-Za-z0-9_])", text), \
                f"{name} leaks before unblinding"
    assert sorted(r["controllers"]["knee"] for r in rows) == ["A", "A", "B", "B", "C", "C"]
    assert all(r["blinded"] and r["study_id"] == state["study_id"] for r in rows)
    assert all(r["subject_id"] == "S01" and r["id"].split("-")[1] == "S01" for r in rows)
    assert {r["study_code"] for r in rows} == {"A", "B", "C"}
    allocation = json.loads((study_dir / ALLOCATION_FILE).read_text())
    assert (study_dir / ALLOCATION_FILE).stat().st_mode & 0o077 == 0  # sealed: owner only
    assert sorted(s["type"] for s in allocation["codes"].values()) == sorted(NAMES)
    for block in state["blocks"]:
        assert set(block["ratings"]) == {"comfort", "confidence"}
        assert all(1 <= v <= 10 for v in block["ratings"].values())


def test_ratings_are_validated(study_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(StudyError, match=r"rating 'comfort' must be a number in \[1, 10\]"):
        record_rating(study_dir, 1, {"comfort": 11})
    with pytest.raises(StudyError, match="unknown rating"):
        record_rating(study_dir, 1, {"pain": 3})
    with pytest.raises(StudyError, match="no block 9"):
        record_rating(study_dir, 9, {"comfort": 3})
    bad = cli("study", "unblind", str(tmp_path), check=False)
    assert bad.returncode == 2 and "not a study directory" in bad.stderr


def test_unblind_reports_per_controller_with_paired_tests(study_dir: Path) -> None:
    before = json.loads(cli("trials", "list", "--json", "--dir", str(study_dir / "trials")).stdout)
    result = cli("study", "unblind", str(study_dir), "--operator", "olivia")
    allocation = json.loads((study_dir / ALLOCATION_FILE).read_text())["codes"]
    for code, spec in allocation.items():
        assert f"{code} = {spec['type']}" in result.stdout
    report = json.loads((study_dir / "report.json").read_text())
    assert report["unblinded_by"] == "olivia" and read_study(study_dir)["status"] == "unblinded"
    by_code = {r["id"]: r["study_code"] for r in before}
    for code, entry in report["controllers"].items():
        mine = [r for r in before if r["study_code"] == code]
        assert entry["blocks"] == 2 and entry["controller"]["type"] == allocation[code]["type"]
        stance = [r["knee_rmse_rad"]["stance"] for r in mine]
        assert entry["stance_rmse_rad"]["mean"] == pytest.approx(sum(stance) / 2, rel=1e-9)
        assert entry["falls"] == sum(r["falls"] for r in mine)
    assert len(report["paired_tests"]) == 3
    for pair in report["paired_tests"]:
        for metric, res in pair["metrics"].items():
            assert res["n_pairs"] == 2, metric
            if "t_test" in res:
                assert 0.0 <= res["t_test"]["p_value"] <= 1.0
    assert set(report["friedman"]) == {"stance_rmse_rad", "swing_rmse_rad", "rating_comfort",
                                       "rating_confidence"}
    after = json.loads(cli("trials", "list", "--json", "--dir", str(study_dir / "trials")).stdout)
    for row in after:
        assert not row["blinded"]
        assert row["controllers"]["knee"] == allocation[by_code[row["id"]]]["type"]
    page = (study_dir / "report.html").read_text()
    assert page.count("<tr>") >= 1 + 3 + 1 + 12 + 1 + 6
    with pytest.raises(StudyError, match="ratings are closed"):
        record_rating(study_dir, 1, {"comfort": 3})


def test_live_block_runs_the_hidden_controller(tmp_path: Path) -> None:
    out = tmp_path / "live"
    db = f"sqlite:///{tmp_path / 'lab.sqlite'}"
    prepared = cli("study", "prepare", str(STUDY), "--out", str(out), "--db", db).stdout
    assert "blocks 1:" in prepared
    result = cli("study", "block", str(out), "--block", "1", "--config",
                 "configs/sim_rubber_floor.yaml", "--duration", "3",
                 "--set", f"telemetry.name=lb{uuid.uuid4().hex[:8]}")
    state = read_study(out)
    block = state["blocks"][0]
    assert f"block 1 ({block['code']})" in result.stdout and len(block["trials"]) == 1
    trial_dir = out / "trials" / block["trials"][0]
    info = json.loads((trial_dir / "trial.json").read_text())
    data = read_record(trial_dir / RECORD_FILE)
    text = json.dumps(info) + _strings(data.metadata) + _strings(data.events) + result.stdout
    for name in NAMES:
        assert not re.search(rf"(?<![A-Za-z0-9_]){name}(?![A-Za-z0-9_])", text), name
    assert info["controllers"]["knee"] == block["code"] and info["subject"] == "S01"
    assert len(data.ticks) == 498  # 3 s at 166 Hz
    rows = json.loads(cli("trials", "list", "--json", "--db", db).stdout)
    assert [(r["id"], r["study_code"], r["blinded"], r["status"]) for r in rows] == [
        (trial_dir.name, block["code"], True, "completed")]
    # the controller that ran is the allocation's (the record's torques say which slot ran
    # what only through the code; the sealed allocation names it)
    allocation = json.loads((out / ALLOCATION_FILE).read_text())["codes"][block["code"]]
    assert allocation["type"] in NAMES
    again = cli("study", "block", str(out), "--block", "1", "--config",
                "configs/sim_rubber_floor.yaml", "--duration", "3", check=False)
    assert again.returncode == 2 and "already has its 1 trial" in again.stderr
