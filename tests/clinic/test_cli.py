"""The clinic's commands as a user runs them: two recorded simulated trials, then
``subjects``, ``trials list/show/compare/export``; the C3D export read back with ezc3d
and compared channel by channel with the MCAP record."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import uuid
from pathlib import Path
from typing import Any

import ezc3d
import numpy as np
import pytest

from framework.clinic.export import ANGLE_POINTS, CHANNELS, channel_values
from framework.trial.mcap_io import read_record
from framework.trial.model import RECORD_FILE
from tests.trials.synthetic import REPO

PROSTHESIS = [sys.executable, "-m", "framework.cli"]


def cli(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    result = subprocess.run([*PROSTHESIS, *args], capture_output=True, text=True, cwd=REPO,
                            timeout=300)
    if check:
        assert result.returncode == 0, result.stderr
    return result


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Two recorded simulated trials (force-sensing QP and trajectory PD), 8 s each."""
    trials = tmp_path_factory.mktemp("clinic") / "trials"
    summaries = {}
    for knee in ("id_clf_qp", "pd"):
        out = cli("run", "configs/sim_rubber_floor.yaml", "--duration", "8", "--record", str(trials),
                  "--json", "--set", f"controllers.knee.type={knee}",
                  "--set", f"telemetry.name=cli{uuid.uuid4().hex[:8]}").stdout
        summaries[knee] = json.loads(out.strip().splitlines()[-1])
    return {"dir": trials, "summaries": summaries}


def test_trials_list_json_after_two_recorded_trials(recorded: dict[str, Any]) -> None:
    rows = json.loads(cli("trials", "list", "--json", "--dir", str(recorded["dir"])).stdout)
    assert [r["controllers"]["knee"] for r in rows] == ["id_clf_qp", "pd"]
    for row in rows:
        summary = recorded["summaries"][row["controllers"]["knee"]]
        walking = summary["walking"]
        assert row["subject_id"] == "subject1" and row["status"] == "completed"
        assert row["controllers"]["ankle"] == "ankle_setpoint_pd"
        assert row["record_path"] == str(Path(summary["trial_dir"]).resolve())
        assert row["steps"] == walking["steps"] >= 8
        falls = sum(1 for r in summary["stop_requests"] if r["kind"] == "fall")
        assert row["falls"] == falls == 0
        assert row["ticks"] == summary["ticks"] == 1328
        for domain in ("stance", "swing"):  # the run summary's numbers (float32 columns)
            assert row["knee_rmse_rad"][domain] == pytest.approx(
                walking["knee_rmse_rad"][domain], abs=1e-6)
    only_pd = json.loads(cli("trials", "list", "--json", "--dir", str(recorded["dir"]),
                             "--controller", "pd").stdout)
    assert [r["controllers"]["knee"] for r in only_pd] == ["pd"]
    assert json.loads(cli("trials", "list", "--json", "--dir", str(recorded["dir"]),
                          "--subject", "nobody").stdout) == []
    text = cli("trials", "list", "--dir", str(recorded["dir"])).stdout
    assert text.count("completed") == 2


def test_subjects_commands_and_their_errors(recorded: dict[str, Any], tmp_path: Path) -> None:
    d = ["--dir", str(tmp_path)]
    assert "added subject S07" in cli("subjects", "add", "S07", "--side", "left", "--height",
                                      "1.8", "--mass", "81", *d).stdout
    bad = cli("subjects", "add", "S07", "--side", "left", *d, check=False)
    assert bad.returncode == 2 and "already exists" in bad.stderr
    bad = cli("subjects", "add", "S08", "--side", "middle", *d, check=False)
    assert bad.returncode == 2 and "--side must be left or right" in bad.stderr
    listed = json.loads(cli("subjects", "list", "--json", *d).stdout)
    assert [(s["id"], s["side"], s["height_m"], s["mass_kg"], s["trials"]) for s in listed] == [
        ("S07", "left", 1.8, 81.0, 0)]
    shown = json.loads(cli("subjects", "show", "subject1", "--json", "--dir",
                           str(recorded["dir"])).stdout)
    assert len(shown["sessions"]) == 1 and len(shown["trials"]) == 2
    missing = cli("subjects", "show", "S99", *d, check=False)
    assert missing.returncode == 2 and "no subject 'S99'" in missing.stderr


def test_trials_show_and_compare(recorded: dict[str, Any], tmp_path: Path) -> None:
    d = ["--dir", str(recorded["dir"])]
    rows = json.loads(cli("trials", "list", "--json", *d).stdout)
    shown = json.loads(cli("trials", "show", rows[0]["id"], "--json", *d).stdout)
    assert shown["id"] == rows[0]["id"] and len(shown["events"]) == shown["event_count"]
    out = tmp_path / "cmp"
    result = cli("trials", "compare", rows[0]["id"], rows[1]["id"], "--out", str(out), *d)
    assert str(out / "index.html") in result.stdout
    table = json.loads((out / "compare.json").read_text())
    for row, cmp in zip(rows, table, strict=True):
        assert cmp["trial_id"] == row["id"] and cmp["controller"] == row["controllers"]["knee"]
        assert cmp["stance_rmse_rad"] == pytest.approx(row["knee_rmse_rad"]["stance"], abs=1e-6)
        assert cmp["cycles"] >= 1
    page = (out / "index.html").read_text()
    for fig in ("knee_tracking", "knee_torque", "rmse"):
        png = (out / f"{fig}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
        assert f"id='fig-{fig}'" in page
    assert page.count("<tr>") == 3
    one = cli("trials", "compare", rows[0]["id"], "--out", str(out), *d, check=False)
    assert one.returncode == 2 and "at least two trials" in one.stderr
    unknown = cli("trials", "compare", rows[0]["id"], "nope", "--out", str(out), *d, check=False)
    assert unknown.returncode == 2 and "no trial 'nope'" in unknown.stderr


def test_c3d_export_reads_back_channel_by_channel(recorded: dict[str, Any], tmp_path: Path) -> None:
    d = ["--dir", str(recorded["dir"])]
    row = json.loads(cli("trials", "list", "--json", *d).stdout)[0]
    target = tmp_path / "trial.c3d"
    cli("trials", "export", row["id"], "--format", "c3d", "--out", str(target), *d)
    ticks = read_record(Path(row["record_path"]) / RECORD_FILE).ticks
    c3d = ezc3d.c3d(str(target))
    labels = c3d["parameters"]["ANALOG"]["LABELS"]["value"]
    assert labels == [c.label for c in CHANNELS]
    assert c3d["parameters"]["ANALOG"]["RATE"]["value"][0] == pytest.approx(166.0)
    assert c3d["parameters"]["ANALOG"]["UNITS"]["value"][7] == "Nm"
    analogs = c3d["data"]["analogs"][0]
    assert analogs.shape == (len(CHANNELS), len(ticks))
    for i, channel in enumerate(CHANNELS):
        expected = np.nan_to_num(channel_values(ticks, channel))
        # C3D stores 32-bit floats: relative 1e-6 of the channel's range
        scale = max(1e-9, float(np.max(np.abs(expected))))
        np.testing.assert_allclose(analogs[i], expected, rtol=0, atol=2e-7 * scale + 1e-12,
                                   err_msg=channel.label)
    torque = analogs[labels.index("knee_torque_cmd")]
    assert float(np.ptp(torque)) > 5.0  # a real walking torque, not zeros
    points = c3d["data"]["points"]
    assert c3d["parameters"]["POINT"]["LABELS"]["value"] == [p[0] for p in ANGLE_POINTS]
    np.testing.assert_allclose(points[0, 0], np.degrees(ticks["joint_pos_rad"][:, 0]), atol=1e-4)
    np.testing.assert_allclose(points[0, 1], np.degrees(ticks["joint_pos_rad"][:, 1]), atol=1e-4)
    bad = cli("trials", "export", row["id"], "--format", "trc", *d, check=False)
    assert bad.returncode == 2 and "unknown export format 'trc'" in bad.stderr


def test_csv_export(recorded: dict[str, Any], tmp_path: Path) -> None:
    d = ["--dir", str(recorded["dir"])]
    row = json.loads(cli("trials", "list", "--json", *d).stdout)[1]
    target = tmp_path / "trial.csv"
    cli("trials", "export", row["id"], "--format", "csv", "--out", str(target), *d)
    ticks = read_record(Path(row["record_path"]) / RECORD_FILE).ticks
    with target.open() as f:
        lines = list(csv.reader(f))
    assert lines[0][:3] == ["seq", "t_s [s]", "knee_angle [rad]"]
    body = np.array([[float(x) for x in line] for line in lines[1:]])
    assert body.shape == (len(ticks), len(CHANNELS) + 1)
    np.testing.assert_array_equal(body[:, 0], ticks["seq"])
    for i, channel in enumerate(CHANNELS):  # repr(float) round-trips exactly
        np.testing.assert_array_equal(body[:, i + 1], channel_values(ticks, channel))
