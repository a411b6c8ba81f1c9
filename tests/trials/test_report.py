"""Trial report: every figure, RMSE numbers equal to the record's score."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from framework.config import load_config
from framework.trial import report_main
from framework.trial.mcap_io import TrialWriter, read_record
from framework.trial.model import RECORD_FILE, create_trial_dir, new_trial_info
from framework.trial.report import FIGURES, ReportError
from framework.trial.scoring import score_ticks
from tests.trials.synthetic import synthetic_ticks

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def make_trial(config_file: Path, parent: Path, ticks: np.ndarray) -> Path:
    info = new_trial_info(load_config(config_file, check_plugins=False))
    trial_dir = create_trial_dir(parent, info)
    writer = TrialWriter(trial_dir / RECORD_FILE)
    writer.write_ticks(ticks)
    writer.write_event({"seq": 0, "t": 2.0, "tick_seq": 400, "wall_ns": 0, "kind": "swap",
                        "source": "operator:x", "detail": "knee -> <pd>"})
    writer.finish()
    return trial_dir


def html_rmse(page: str, name: str) -> float:
    match = re.search(rf'id="{name}" data-value="([^"]+)"', page)
    assert match is not None, name
    return float(match.group(1))


@pytest.mark.slow
def test_report_of_a_30_step_trial_has_every_figure_and_the_record_rmse(
        config_file: Path, tmp_path: Path) -> None:
    ticks = synthetic_ticks(200 * 46, 200.0, stance_err_rad=0.04, swing_err_rad=0.015)
    trial_dir = make_trial(config_file, tmp_path, ticks)
    index = report_main(trial_dir)
    page = index.read_text()
    for name in FIGURES:
        png = index.parent / f"{name}.png"
        assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 10_000, name
        assert f'id="fig-{name}"' in page
    score = score_ticks(read_record(trial_dir / RECORD_FILE).ticks)
    assert score.steps >= 30 and score.cycles_scored == 11
    assert html_rmse(page, "stance_rmse_rad") == score.stance_rmse_rad
    assert html_rmse(page, "swing_rmse_rad") == score.swing_rmse_rad
    # the synthetic error has RMS 0.04 rad in stance and 0.015 rad in swing (plus 2 mrad noise)
    assert abs(score.stance_rmse_rad - 0.04) < 0.003
    assert abs(score.swing_rmse_rad - 0.015) < 0.003
    assert "knee -&gt; &lt;pd&gt;" in page  # events are escaped


def test_report_without_ticks_is_a_clear_error(config_file: Path, tmp_path: Path) -> None:
    trial_dir = make_trial(config_file, tmp_path, synthetic_ticks(10)[:0])
    with pytest.raises(ReportError, match="no recorded ticks"):
        report_main(trial_dir)
