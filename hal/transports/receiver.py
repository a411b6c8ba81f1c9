"""A daemon thread that repeats one blocking-with-timeout receive step."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)


class ReceiverThread:
    """Calls ``step()`` until stopped; ``step`` must return within ~0.1 s.

    An exception in ``step`` is logged, counted in ``failures`` and the thread
    carries on (a malformed frame must never kill a receiver); ``on_error``
    sees each exception.
    """

    def __init__(self, name: str, step: Callable[[], None],
                 on_error: Callable[[BaseException], None] | None = None) -> None:
        self.name = name
        self._step = step
        self._on_error = on_error
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.failures = 0

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 1.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and not self._stop.is_set()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._step()
            except Exception as exc:  # keep receiving: count, log, report
                self.failures += 1
                if self.failures <= 5:
                    log.warning("%s: receive step failed: %s", self.name, exc)
                if self._on_error is not None:
                    self._on_error(exc)
                self._stop.wait(0.01)
