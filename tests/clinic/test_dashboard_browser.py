"""The clinic in a real browser (Debian chromium): the subject picker backed by the
trial database, a subject's history page with the comparison view, live per-step
metrics, a blinded study panel (codes only until an operator unblinds), the tablet
layout at 1024x768 and the controls by role."""

from __future__ import annotations

import json
import os
import re
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml
from playwright.sync_api import Browser, Page

from framework.clinic.db import TrialDatabase
from tests.clinic.test_cli import cli
from tests.dashboard.conftest import OPERATOR_TOKEN, VIEWER_TOKEN, free_port, wait_for, write_config
from tests.dashboard.synthetic import SyntheticLoop
from tests.dashboard.test_browser import _process, chromium_browser
from tests.trials.synthetic import REPO

pytestmark = [pytest.mark.browser, pytest.mark.slow]
ARTIFACTS = REPO / "artifacts" / "clinic"
SECRET = ("id_clf_qp", "pd")


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with chromium_browser(ARTIFACTS) as chromium:
        yield chromium


@pytest.fixture(scope="module")
def clinic(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Subject S01 with two recorded simulated trials and a finished blinded study."""
    root = tmp_path_factory.mktemp("clinicdash")
    trials = root / "trials"
    db_url = f"sqlite:///{trials / 'clinic.sqlite'}"
    cli("subjects", "add", "S01", "--side", "right", "--height", "1.75", "--mass", "74",
        "--dir", str(trials))
    for knee in ("id_clf_qp", "pd"):
        cli("run", "configs/sim_rubber_floor.yaml", "--duration", "7", "--record", str(trials),
            "--set", f"controllers.knee.type={knee}", "--set", "trial.subject_id=S01",
            "--set", f"telemetry.name=cd{uuid.uuid4().hex[:8]}")
    study = yaml.safe_load((REPO / "configs/studies/blinded_abc.yaml").read_text())
    study.update(name="short_ab", base=str(REPO / "configs/sim_rubber_floor.yaml"),
                 controllers=[{"type": "id_clf_qp"}, {"type": "pd"}], trial_duration_s=4.0)
    study_file = root / "short_ab.yaml"
    study_file.write_text(yaml.safe_dump(study))
    cli("study", "run", str(study_file), "--out", str(root / "study"), "--db", db_url)
    return {"root": root, "trials": trials, "db": db_url, "study": root / "study"}


def _wait_js(page: Any, expression: str, timeout: float = 10000) -> None:
    """Poll a page expression until it is true. (``wait_for_function`` builds its
    predicate with ``new Function``, which the dashboard's CSP refuses, as it should;
    ``evaluate`` goes through the debugger protocol, outside the page's CSP.)"""
    deadline = time.monotonic() + timeout / 1000.0
    while not page.evaluate(expression):
        if time.monotonic() > deadline:
            raise AssertionError(f"still false after {timeout / 1000.0:.0f} s: {expression}")
        time.sleep(0.05)


def _login(browser: Browser, base: str, token: str, width: int = 1024, height: int = 768) -> Page:
    page = browser.new_context(viewport={"width": width, "height": height}).new_page()
    page.goto(f"{base}/login")
    page.fill("#token", token)
    page.click("#login")
    page.wait_for_url(f"{base}/")
    page.goto(f"{base}/?dpr=0.5")
    _wait_js(page, "document.getElementById('loop-status').textContent === 'loop live'",
                           timeout=15000)
    return page


def _msg(page: Page, needle: str) -> str:
    _wait_js(page, f"document.getElementById('msg').textContent.includes({needle!r})",
                           timeout=10000)
    return str(page.locator("#msg").text_content())


def _visible_text(page: Page) -> str:
    return str(page.evaluate("document.body.innerText"))


def test_clinic_dashboard(browser: Browser, clinic: dict[str, Any], tmp_path: Path,
                          telemetry_name: str) -> None:
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    config = write_config(tmp_path / "trial.yaml", telemetry_name, port=port)
    data = yaml.safe_load(config.read_text())
    data["recording"] = {"dir": str(clinic["trials"])}
    config.write_text(yaml.safe_dump(data))
    env = {**os.environ, "PROSTHESIS_STUDY_DIR": str(clinic["study"])}
    with SyntheticLoop(telemetry_name, rate_hz=500) as loop, \
            _process([sys.executable, "-m", "dashboard", str(config)], env,
                     ARTIFACTS / "dashboard.log"):
        wait_for(lambda: httpx.get(f"{base}/api/state", headers={
            "Authorization": f"Bearer {OPERATOR_TOKEN}"}, timeout=2).status_code == 200
                 if _up(base) else False, 30.0, 0.2)
        page = _login(browser, base, OPERATOR_TOKEN)

        # -- tablet layout: the 3D view keeps its middle, no WebGL notice, e-stop in reach
        frame = page.frame_locator("#view")
        frame.locator(".uplot canvas").first.wait_for(timeout=30000)
        view = page.frames[1]
        _wait_js(view, "document.getElementById('clinic-view-css') !== null", timeout=10000)
        geometry = view.evaluate("""() => {
            const p = document.querySelector('[data-floating-window]').getBoundingClientRect();
            const n = [...document.querySelectorAll('.mantine-Notifications-root')]
                .map(e => e.getBoundingClientRect()).filter(r => r.width * r.height > 0).length;
            return {left: p.left, right: p.right, width: innerWidth, height: innerHeight, notices: n};
        }""")
        assert geometry["width"] == 1024  # the controls are a drawer: the view has the width
        assert geometry["left"] >= 0.6 * geometry["width"], geometry  # the leg in the middle is clear
        assert geometry["notices"] == 0
        assert page.locator("#hdr-estop").is_visible()
        side = page.locator("#side").bounding_box()
        assert side is not None and side["x"] + side["width"] <= 0  # drawer closed, off screen
        page.screenshot(path=str(ARTIFACTS / "tablet_1024x768.png"))
        page.click("#hdr-estop")
        _msg(page, "e-stop: applied")
        assert loop.estop
        page.click("#drawer-toggle")
        _wait_js(page, "document.getElementById('side').getBoundingClientRect().x >= 0",
                               timeout=5000)
        page.click("#reset")
        _msg(page, "reset: applied")

        # -- subject picker: the database's subjects, create one, choose one for the trial
        _wait_js(page, "document.querySelectorAll('#subject-select option').length > 0",
                               timeout=10000)
        options = page.locator("#subject-select option").all_text_contents()
        assert options == ["S01 (right, 6 trials)"]  # 2 recorded + 4 study trials
        page.locator("#subject-new summary").click()
        page.fill("#new-id", "S09")
        page.select_option("#new-side", "left")
        page.fill("#new-height", "1.62")
        page.click("#subject-create")
        _msg(page, "subject S09: created")
        db = TrialDatabase(clinic["db"])
        created = db.get_subject("S09")
        assert created is not None and (created.side, created.height_m) == ("left", 1.62)
        page.select_option("#subject-select", "S01")
        page.click("#subject-use")
        _msg(page, "subject: applied")
        assert ("trial_meta", "olivia", {"fields": {"subject": "S01"}}) in loop.commands_seen

        # -- live per-step metrics (the synthetic knee trails its desired by 0.02 rad)
        _wait_js(page, "document.querySelectorAll('#step-table tbody tr').length >= 3",
                               timeout=20000)
        rows = page.locator("#step-table tbody tr").all()
        cells = [r.locator("td").all_text_contents() for r in rows]
        for _step, cadence, stance, rmse_st, rmse_sw, _, peak_sw in cells:
            assert float(cadence) == pytest.approx(120.0, abs=0.2)  # 1 s strides
            assert float(stance) == pytest.approx(0.6, abs=0.01)
            assert float(rmse_st) == pytest.approx(0.02, abs=1e-3)
            assert float(rmse_sw) == pytest.approx(0.02, abs=1e-3)
            assert float(peak_sw) == pytest.approx(0.65, abs=0.01)
        assert page.locator("#step-chart g.step rect").count() >= 6

        # -- blinded study: codes only on the page until an operator unblinds
        page.locator("#study").wait_for(state="visible")
        page.locator("#study").scroll_into_view_if_needed()
        text = _visible_text(page)
        codes = page.locator("#study-blocks td.code").all_text_contents()
        assert sorted(codes) == ["A", "A", "B", "B"]
        api_study = httpx.get(f"{base}/api/study", headers={"Authorization": f"Bearer {VIEWER_TOKEN}"}).json()
        for name in SECRET:
            assert not re.search(rf"(?<![A-Za-z0-9_]){name}(?![A-Za-z0-9_])", text + json.dumps(api_study))
        page.select_option("#rate-block", "2")
        page.fill("[data-rating=comfort]", "7")
        page.fill("[data-rating=confidence]", "4")
        page.click("#rate-save")
        _msg(page, "ratings of block 2: saved")
        stored = json.loads((clinic["study"] / "study.json").read_text())["blocks"][1]["ratings"]
        assert stored == {"comfort": 7.0, "confidence": 4.0}
        page.fill("[data-rating=comfort]", "12")
        page.click("#rate-save")
        assert "must be a number in [1, 10]" in _msg(page, "ratings refused (422)")
        page.screenshot(path=str(ARTIFACTS / "study_blinded.png"), full_page=True)
        page.on("dialog", lambda d: d.accept())
        page.click("#study-unblind")
        _msg(page, "study unblinded")
        allocation = json.loads((clinic["study"] / "allocation.json").read_text())["codes"]
        shown = str(page.locator("#study-unblinded").text_content())
        for code, spec in allocation.items():
            assert f"{code} = {spec['type']}" in shown
        assert page.locator("#study-unblind").is_disabled()
        page.screenshot(path=str(ARTIFACTS / "study_unblinded.png"), full_page=True)

        # -- history page: the subject's trials, two compared
        page.goto(f"{base}/history?subject=S01")
        _wait_js(page, "document.querySelectorAll('#trials tbody tr').length === 6",
                               timeout=10000)
        recorded = [t for t in db.trials(subject="S01") if not t.study_id]
        for row in recorded:
            page.check(f"input[data-trial='{row.id}']")
        page.click("#compare")
        page.locator("#comparison").wait_for(state="visible")
        assert page.locator("#compare-table tbody tr").count() == 2
        for svg in ("knee-stance", "knee-swing", "torque-stance", "torque-swing"):
            assert page.locator(f"#plot-{svg} polyline.series").count() >= 2
        heights = {(b.get_attribute("data-trial"), b.get_attribute("data-domain")):
                   float(b.get_attribute("height") or 0) for b in page.locator("#plot-rmse rect.bar").all()}
        stance = {r.id: r.knee_rmse_stance for r in recorded}
        a, b = recorded
        assert stance[a.id] is not None and stance[b.id] is not None
        ratio = heights[(a.id, "stance")] / heights[(b.id, "stance")]
        assert ratio == pytest.approx(stance[a.id] / stance[b.id], rel=1e-3)
        page.screenshot(path=str(ARTIFACTS / "history_compare.png"), full_page=True)
        page.context.close()

        # -- a viewer sees the operator's controls disabled; the e-stop works for everyone
        viewer = _login(browser, base, VIEWER_TOKEN, 1400, 900)
        for button in ("trial-start", "trial-stop", "swap-knee", "gains-apply", "subject-use",
                       "subject-create", "meta-save", "reset"):
            assert viewer.locator(f"#{button}").is_disabled(), button
        assert viewer.locator("#estop").is_enabled() and viewer.locator("#mark").is_enabled()
        refused = viewer.evaluate("""async () => (await fetch('/api/subjects', {method: 'POST',
            headers: {'Content-Type': 'application/json'}, body: JSON.stringify({id: 'S10', side: 'left'})})).status""")
        assert refused == 403 and db.get_subject("S10") is None
        viewer.screenshot(path=str(ARTIFACTS / "viewer_laptop.png"))
        viewer.context.close()
        db.close()


def _up(base: str) -> bool:
    try:
        httpx.get(f"{base}/login", timeout=1)
        return True
    except httpx.HTTPError:
        return False


def test_phone_keeps_the_estop_reachable(browser: Browser, tmp_path: Path,
                                         telemetry_name: str) -> None:
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    config = write_config(tmp_path / "trial.yaml", telemetry_name, port=port)
    data = yaml.safe_load(config.read_text())
    data["recording"] = {"dir": str(tmp_path / "trials")}
    config.write_text(yaml.safe_dump(data))
    with SyntheticLoop(telemetry_name, rate_hz=500) as loop, \
            _process([sys.executable, "-m", "dashboard", str(config)], dict(os.environ),
                     ARTIFACTS / "phone.log"):
        wait_for(lambda: _up(base), 30.0, 0.2)
        page = _login(browser, base, VIEWER_TOKEN, 390, 844)
        box = page.locator("#hdr-estop").bounding_box()
        assert box is not None and box["y"] + box["height"] <= 60 and box["width"] >= 60
        page.click("#hdr-estop")
        _msg(page, "e-stop: applied")
        deadline = time.monotonic() + 5
        while not loop.estop:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        page.screenshot(path=str(ARTIFACTS / "phone.png"))
        page.context.close()
