"""A daemon thread that repeats one blocking-with-timeout step.

Every background thread of the HAL (driver receivers, emulator command readers,
gateways, the device clock, watchdogs) is one of these, so start and stop are
written once: idempotent, stop-aware waits, an exception in a step never kills
the thread.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)


class ReceiverThread:
    """Calls ``step()`` until stopped; ``step`` must return within ~0.1 s.

    An exception in ``step`` is logged, counted in ``failures`` and the thread
    carries on (a malformed frame must never kill a receiver); ``on_error``
    sees each exception. A step that has to pause uses :meth:`wait` (returns
    early, True, when a stop is requested); a step that is done for good calls
    :meth:`request_stop` (e.g. the peer said goodbye).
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
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)

    def request_stop(self) -> None:
        """End the loop after the current step (callable from the step itself)."""
        self._stop.set()

    def wait(self, timeout_s: float) -> bool:
        """Sleep up to ``timeout_s``; True when a stop was requested."""
        return self._stop.wait(timeout_s)

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    @property
    def running(self) -> bool:
        return self._thread is not None and not self._stop.is_set()

    def join(self, timeout_s: float) -> bool:
        """Wait for the thread to end by itself; True when it has."""
        thread = self._thread
        if thread is None:
            return True
        thread.join(timeout_s)
        return not thread.is_alive()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._step()
            except Exception as exc:  # keep receiving: count, log, report
                self.failures += 1
                if self.failures <= 5:
                    log.warning("%s: step failed: %s", self.name, exc)
                if self._on_error is not None:
                    self._on_error(exc)
                self._stop.wait(0.01)
