"""The dashboard process: telemetry source, command service, viser view and
the frame pump that drives them, and the uvicorn server for the one public port."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from typing import Any

from dashboard.auth import Authenticator
from dashboard.commands import CommandService
from dashboard.source import Frame, TelemetrySource
from framework.config.models import RunConfig
from framework.registry import Registry

log = logging.getLogger(__name__)


class FrameHub:
    """Hands frames from the pump thread to WebSocket tasks on the asyncio loop."""

    def __init__(self) -> None:
        self.frame: Frame | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._event: asyncio.Event | None = None

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        if self._loop is not loop:
            self._loop = loop
            self._event = asyncio.Event()

    def publish(self, frame: Frame) -> None:
        self.frame = frame
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # loop closing during shutdown
                loop.call_soon_threadsafe(self._notify)

    def _notify(self) -> None:
        event = self._event
        self._event = asyncio.Event()
        if event is not None:
            event.set()

    async def next(self, after: int, timeout_s: float = 1.0) -> Frame | None:
        """The first frame newer than ``after`` (None on timeout)."""
        self.bind(asyncio.get_running_loop())
        frame = self.frame
        if frame is not None and frame.number > after:
            return frame
        event = self._event
        assert event is not None
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(event.wait(), timeout_s)
        frame = self.frame
        return frame if frame is not None and frame.number > after else None


class Dashboard:
    """Everything but the HTTP layer. ``start`` runs the frame pump thread."""

    def __init__(self, config: RunConfig, registry: Registry | None = None,
                 with_viewer: bool = True, environ: dict[str, str] | None = None) -> None:
        self.config = config
        self.auth = Authenticator(config.dashboard, environ)
        self.source = TelemetrySource(config)
        self.commands = CommandService(config, registry)
        self.hub = FrameHub()
        self.trial_meta: dict[str, Any] = {
            "subject": config.subject.name, "operator": config.trial.operator,
            "site": config.trial.site, "notes": config.trial.notes}
        self.view: Any = None
        if with_viewer:
            from dashboard.scene import LiveView  # viser starts a server thread on import use

            self.view = LiveView(config, config.dashboard.viser_port)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frame_errors = 0

    @property
    def viser_port(self) -> int | None:
        return int(self.view.port) if self.view is not None else None

    def pump_once(self) -> Frame:
        frame = self.source.poll()
        for pending in self.commands.observe(frame.new_events):
            if pending.cmd == "trial_meta" and pending.status == "applied":
                self.trial_meta.update(pending.args.get("fields", {}))
        if self.view is not None:
            try:
                self.view.publish(frame)
            except Exception:  # a view bug must not stop REST, e-stop or streaming
                self.frame_errors += 1
                log.exception("live view publish failed")
        self.hub.publish(frame)
        return frame

    def _run(self) -> None:
        period = 1.0 / self.config.dashboard.publish_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self.pump_once()
            except Exception:
                self.frame_errors += 1
                log.exception("frame pump failed")
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:
                next_t = time.monotonic()  # fell behind: do not burst to catch up
            self._stop.wait(max(0.0, delay))

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="dashboard-frames", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self.view is not None:
            with contextlib.suppress(Exception):
                self.view.stop()
        self.commands.close()
        self.source.close()

