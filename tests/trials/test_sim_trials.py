"""Simulated trials end to end: `prosthesis run --record` with the simulated
world and the force-sensing ID-CLF-QP, then kill -9, report and replay."""

from __future__ import annotations

import os
import re
import subprocess
import uuid
from pathlib import Path

import numpy as np
import pytest

from framework.trial import replay_main, report_main
from framework.trial.mcap_io import read_record
from framework.trial.model import RECORD_FILE, load_trial_info
from framework.trial.report import FIGURES
from framework.trial.scoring import score_ticks
from tests.trials.kill9 import PROSTHESIS, assert_survives_kill, kill9_recorded_run
from tests.trials.synthetic import REPO


def sim_config(path: Path, name: str, extra: str = "") -> Path:
    path.write_text(
        f"device: {REPO / 'configs/devices/ampro3.yaml'}\n"
        f"subject: {REPO / 'configs/subjects/subject1.yaml'}\n"
        f"gait: {REPO / 'configs/gaits/normative.yaml'}\n"
        "hal: {mode: sim}\n"
        "controllers:\n"
        "  knee: {type: id_clf_qp, alternatives: [{type: id_clf_qp_no_sensor}]}\n"
        "  ankle: {type: ankle_setpoint_pd}\n"
        f"sim: {{terrain: {REPO / 'configs/terrains/rubber_floor.yaml'}, seed: 4}}\n"
        "recording: {flush_interval_s: 0.25}\n"
        f"telemetry: {{name: {name}}}\n" + extra)
    return path


@pytest.fixture(scope="module")
def walked_trial(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A simulated trial of at least 30 prosthesis steps, recorded by the recorder process."""
    base = tmp_path_factory.mktemp("sim")
    config = sim_config(base / "sim.yaml", f"st{os.getpid()}_{uuid.uuid4().hex[:6]}")
    result = subprocess.run([*PROSTHESIS, "run", str(config), "--duration", "48", "--record",
                             str(base / "trials")], capture_output=True, text=True, cwd=REPO,
                            timeout=240, check=True)
    return Path(result.stdout.splitlines()[0].split("=", 1)[1])


@pytest.mark.slow
def test_report_of_a_30_step_simulated_trial(walked_trial: Path) -> None:
    data = read_record(walked_trial / RECORD_FILE)
    assert data.complete and load_trial_info(walked_trial).loss.ticks_lost == 0
    score = score_ticks(data.ticks)
    assert score.steps >= 30, f"the simulated subject walked only {score.steps} steps"
    assert score.cycles_scored == 11
    index = report_main(walked_trial)
    page = index.read_text()
    for name in FIGURES:
        assert (index.parent / f"{name}.png").stat().st_size > 10_000, name
    for name in ("stance_rmse_rad", "swing_rmse_rad"):
        match = re.search(rf'id="{name}" data-value="([^"]+)"', page)
        assert match is not None
        assert float(match.group(1)) == getattr(score, name)
    assert np.isfinite(data.ticks["clf_v"]).mean() > 0.9  # the QP controller filled V


@pytest.mark.slow
def test_replay_through_the_same_controller_reproduces_torques(walked_trial: Path) -> None:
    result = replay_main(walked_trial, "id_clf_qp", [])
    assert result["gaps"] == 0 and result["ticks"] > 7000
    assert result["max_abs_diff_nm"]["knee"] <= 1e-9
    assert result["max_abs_diff_nm"]["ankle"] <= 1e-9
    assert result["recorded_rms_nm"]["knee"] > 1.0


@pytest.mark.slow
def test_replay_through_another_controller_runs(walked_trial: Path) -> None:
    result = replay_main(walked_trial, "id_clf_qp_no_sensor", [])
    assert result["ticks"] > 7000
    assert result["qp_status"].get("solved", 0) > 0.9 * result["ticks"]
    assert result["rms_diff_nm"]["knee"] > 1e-3  # without the sensors its torques differ


@pytest.mark.slow
def test_kill9_of_a_simulated_trial(tmp_path: Path) -> None:
    # a random moment 2-5 s of loop time (166 Hz) into the trial, as a tick count
    kill_after = int(np.random.default_rng(7).integers(2 * 166, 5 * 166))
    config = sim_config(tmp_path / "sim.yaml", f"sk{os.getpid()}_{uuid.uuid4().hex[:6]}",
                        "scheduler: {realtime: true}\n")
    data, before = kill9_recorded_run(config, tmp_path / "trials", kill_after_ticks=kill_after)
    assert_survives_kill(data, before)
    assert set(data.schemas) >= {"/joint_states", "/controller", "/insole", "/sim_truth", "/events"}
    assert np.isfinite(data.ticks["true_q"]).all()
