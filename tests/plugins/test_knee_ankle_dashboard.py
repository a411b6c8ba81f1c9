"""The dashboard shows the knee-ankle controller's stance sub-domain from the tick record."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from dashboard.scene import LiveView
from dashboard.source import Frame, LoopHealth, LoopStatus
from dashboard.state import tick_summary
from framework.config.loader import load_config
from framework.signals import ControllerOutput
from framework.telemetry.pack import _pack_controllers
from framework.telemetry.record import empty_tick

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sim_knee_ankle_rubber_floor.yaml"


def _frame(domain: int, contact: int) -> Frame:
    tick = empty_tick()
    tick["domain"], tick["contact_domain"], tick["phase"] = domain, contact, 0.4
    return Frame(1, LoopStatus.LIVE, 0, tick, {}, LoopHealth(), (), np.zeros((0, 2)), (), ())


@pytest.mark.parametrize(("domain", "contact", "text"), [
    (0, 1, "domain stance (heel strike)"), (0, 2, "domain stance (flat foot)"),
    (0, 3, "domain stance (toe roll)"), (1, 0, "domain non-stance,"), (0, 0, "domain stance,"),
])
def test_status_line_names_the_stance_sub_domain(domain: int, contact: int, text: str) -> None:
    view = SimpleNamespace(config=load_config(CONFIG, []))
    md = LiveView._status_md(view, _frame(domain, contact))  # type: ignore[arg-type]
    assert text in md, md
    assert tick_summary(_frame(domain, contact).tick)["contact_domain"] == contact  # type: ignore[arg-type]


def test_controller_output_reaches_the_record_field() -> None:
    rec = empty_tick()
    fields = {name: rec[name] for name in rec.dtype.names or ()}
    _pack_controllers(fields, {"knee": ControllerOutput({"knee": 1.0, "ankle": 2.0}, contact_domain=2)})
    assert int(rec["contact_domain"]) == 2
    rec = empty_tick()
    fields = {name: rec[name] for name in rec.dtype.names or ()}
    _pack_controllers(fields, {"knee": ControllerOutput({"knee": 1.0})})  # a single-domain controller
    assert int(rec["contact_domain"]) == 0


def test_the_standing_by_knee_slot_is_shown_as_standing_by() -> None:
    """While the two-joint QP (ankle slot) runs, the knee slot's id_clf_qp stands by: the
    dashboard says so instead of showing it as the knee's controller, and stops saying so
    the tick the QP is on its fallback (then the knee slot commands the knee again)."""
    import msgspec

    from dashboard.state import active_controllers
    from framework.loop import ControlLoop

    config = load_config(CONFIG, ["telemetry.name=test_standby", "duration_s=1",
                                  "scheduler.realtime=false"])
    loop = ControlLoop.from_config(config, telemetry=False)
    loop.services.start()
    loop.hal.start()
    try:
        for i in range(20):
            assert loop.tick(i, i * loop.dt, 0.0)
        metadata = msgspec.to_builtins(loop.metadata())
        tick = loop.rec.copy()
    finally:
        loop.hal.stop()
        loop.services.stop()
        loop.close()
    assert metadata["takeovers"] == {"ankle": {"knee_ankle_id_clf_qp": ["knee"]}}
    frame = Frame(1, LoopStatus.LIVE, 0, tick, {}, LoopHealth(), (), np.zeros((0, 2)), (), (),
                  metadata=metadata)
    shown = active_controllers(frame, config)
    assert shown["ankle"]["type"] == "knee_ankle_id_clf_qp" and shown["ankle"]["standby_for"] is None
    assert shown["knee"]["type"] == "id_clf_qp" and shown["knee"]["standby_for"] == "ankle"
    view = SimpleNamespace(config=config)
    assert "knee: `id_clf_qp` (standing by: ankle commands it)" in LiveView._status_md(view, frame)  # type: ignore[arg-type]
    ankle = metadata["joints"].index("ankle")
    tick["fallback_active"][ankle] = 1  # the QP failed: its fallback runs, the knee slot steps in
    assert active_controllers(frame, config)["knee"]["standby_for"] is None


@pytest.mark.browser
@pytest.mark.slow
def test_the_page_shows_heel_strike_flat_foot_and_toe_roll(tmp_path: Path, telemetry_name: str) -> None:
    """A real knee-ankle trial (``prosthesis run`` of the shipped rubber-floor config, real
    time, the dashboard its child process) in Debian's chromium: the status line names each
    stance sub-domain as the foot rolls, and the phase plot has the sub-domain trace."""
    import os
    import time

    from playwright.sync_api import expect

    from tests.dashboard.conftest import free_port
    from tests.dashboard.test_browser import (
        ENV_TOKENS,
        PAGE_TIMEOUT_MS,
        REPO,
        _login,
        _process,
        _wait_http,
        chromium_browser,
    )
    from tests.waiting import DEFAULT_TIMEOUT_S

    port = free_port()
    base = f"http://127.0.0.1:{port}"
    argv = [str(REPO / ".venv/bin/prosthesis"), "run", "configs/sim_knee_ankle_rubber_floor.yaml",
            "--duration", "120", "--set", f"dashboard.port={port}", "--set", f"telemetry.name={telemetry_name}",
            "--set", "dashboard.enabled=true", "--set", "recording.enabled=false"]
    seen: set[str] = set()
    wanted = {"heel strike", "flat foot", "toe roll"}
    with chromium_browser(tmp_path) as browser, \
            _process(argv, {**os.environ, **ENV_TOKENS}, tmp_path / "knee_ankle_trial.log"):
        token = ENV_TOKENS["PROSTHESIS_OPERATOR_TOKEN"]
        _wait_http(f"{base}/api/state", token)
        page = _login(browser, base, token)
        view = page.frame_locator("#view")
        status = view.get_by_text("Loop live").first  # the status markdown
        expect(status).to_be_visible(timeout=PAGE_TIMEOUT_MS)
        # each stance shows heel strike for ~50 ms and toe roll for ~0.6 s: sample the status
        # line until all three were on the page (a deadline against a hang, not a speed check)
        deadline = time.monotonic() + 4 * DEFAULT_TIMEOUT_S
        while not wanted <= seen and time.monotonic() < deadline:
            text = str(view.locator("body").inner_text())
            seen.update(name for name in wanted if f"domain stance ({name})" in text)
        assert seen == wanted, seen
        expect(view.get_by_text("stance sub-domain (1 heel, 2 flat, 3 toe)").first).to_be_attached(
            timeout=PAGE_TIMEOUT_MS)
        page.screenshot(path=str(tmp_path / "knee_ankle_live.png"))
        page.context.close()
