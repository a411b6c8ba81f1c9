"""The history page honours the comparison's ``Retry-After`` (red team, session 23).

Found: with both comparison places taken (``COMPARE_CONCURRENCY``), ``GET /api/compare``
answers 503 with ``Retry-After: 1``, and the page showed "compare refused (503)" and stopped:
the clinician had to click again at the right moment. Now the page waits the header's
seconds, shows "comparison busy, retrying in N s", tries again (at most 20 times), then shows
the comparison.

Real parts: Debian's chromium through playwright, the app on a real uvicorn server, a SQLite
trial database and two MCAP records written by the recorder's TrialWriter from synthetic
walking ticks (no simulator needed for a comparison). The places are held by taking them,
and released by the test once the page shows that it is waiting.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from playwright.sync_api import Browser, expect

from dashboard.clinic import COMPARE_CONCURRENCY
from dashboard.server import Dashboard
from framework.clinic.db import TrialDatabase, TrialOutcome, utc_now
from framework.config.loader import load_config
from framework.trial.mcap_io import TrialWriter
from framework.trial.model import RECORD_FILE
from tests.dashboard.conftest import VIEWER_TOKEN, write_config
from tests.dashboard.test_browser import chromium_browser
from tests.dashboard.test_security import Served
from tests.trials.synthetic import REPO, synthetic_ticks

pytestmark = [pytest.mark.browser, pytest.mark.slow]
ARTIFACTS = REPO / "artifacts" / "dashboard"
PAGE_TIMEOUT_MS = 60_000  # a bound on a hang on a loaded machine, not a speed


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with chromium_browser(ARTIFACTS) as chromium:
        yield chromium


def _trials(trials: Path) -> list[str]:
    """Subject S01 with two finished trials (synthetic walking, 30 s at 200 Hz each)."""
    db = TrialDatabase(f"sqlite:///{trials / 'clinic.sqlite'}")
    db.add_subject("S01", side="right", height_m=1.75, mass_kg=74.0)
    ids = []
    for i, knee in enumerate(("pd", "id_clf_qp")):
        trial_id = f"t{i}_{knee}"
        trial_dir = trials / trial_id
        trial_dir.mkdir(parents=True)
        writer = TrialWriter(trial_dir / RECORD_FILE, flush_interval_s=1e9)
        writer.write_ticks(synthetic_ticks(6000, seed=i, stance_err_rad=0.03 + 0.02 * i))
        writer.finish()
        db.start_trial(trial_id=trial_id, subject_id="S01", device="ampro3", operator="olivia", site="lab",
                       terrain="configs/terrain/flat.yaml", hal_mode="sim", controllers={"knee": knee},
                       params_hash={}, knee_controller=knee, start_utc=utc_now(), record_path=str(trial_dir),
                       config_hash="0" * 64)
        db.complete_trial(trial_id, TrialOutcome(stop_utc=utc_now(), stop_reason="completed", steps=20,
                                                 knee_rmse_stance=None, knee_rmse_swing=None, cycles_scored=18,
                                                 falls=0, events=[], ticks=6000))
        ids.append(trial_id)
    db.close()
    return ids


def test_the_compare_page_waits_for_a_place_and_then_shows_the_comparison(
        browser: Browser, tmp_path: Path, telemetry_name: str) -> None:
    trials = tmp_path / "trials"
    ids = _trials(trials)
    path = write_config(tmp_path / "trial.yaml", telemetry_name)
    data = yaml.safe_load(path.read_text())
    data["recording"] = {"dir": str(trials)}
    path.write_text(yaml.safe_dump(data))
    dash = Dashboard(load_config(path), with_viewer=False, environ={})
    with Served(dash) as served:
        places = served.server.config.app.state.clinic.comparisons
        for _ in range(COMPARE_CONCURRENCY):  # both places taken: comparisons being computed
            assert places.acquire(blocking=False)
        held = COMPARE_CONCURRENCY
        page = browser.new_context(viewport={"width": 1200, "height": 900}).new_page()
        try:
            page.goto(f"{served.base}/login")
            page.fill("#token", VIEWER_TOKEN)
            page.click("#login")
            page.wait_for_url(f"{served.base}/")
            page.goto(f"{served.base}/history?subject=S01")
            expect(page.locator("#trials tbody tr")).to_have_count(2, timeout=PAGE_TIMEOUT_MS)
            for trial_id in ids:
                page.check(f"input[data-trial='{trial_id}']")
            page.click("#compare")
            # before: "compare refused (503): 2 comparisons are being computed: try again"
            expect(page.locator("#msg")).to_contain_text("comparison busy, retrying in 1 s",
                                                         timeout=PAGE_TIMEOUT_MS)
            assert page.locator("#comparison").is_hidden()
            page.screenshot(path=str(ARTIFACTS / "compare_busy.png"))
            while held:  # the comparisons in flight end
                places.release()
                held -= 1
            expect(page.locator("#comparison")).to_be_visible(timeout=PAGE_TIMEOUT_MS)
            expect(page.locator("#compare-table tbody tr")).to_have_count(2)
            assert sorted(page.locator("#compare-table tbody td:first-child").all_text_contents()) == sorted(ids)
            assert page.locator("#msg").text_content() == ""
            for svg in ("knee-stance", "knee-swing", "torque-stance", "torque-swing"):
                assert page.locator(f"#plot-{svg} polyline.series").count() >= 2
            page.screenshot(path=str(ARTIFACTS / "compare_after_retry.png"), full_page=True)
        finally:
            for _ in range(held):
                places.release()
            page.context.close()
    dash.stop()
