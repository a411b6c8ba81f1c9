"""Trial commands: validated here, sent through the loop's mailbox, and
tracked until the loop answers in the event ring.

Validation happens before anything is sent: a swap only to a controller
configured for that slot, gains only inside the bounds its pydantic
``Config`` declares. The loop remains the authority (it may still reject),
and its answer (``command_applied`` / ``command_rejected`` naming the
command id) is matched back to the request.

Commands to the queue are sent by one sender thread of their own, in the order the
requests were accepted (:meth:`CommandService.submit`): never behind work in the
server's shared thread pool (clinic reads, password checks), and never reordered by
two threads racing for room in a full queue. Waiting for an answer takes no thread
(:meth:`Pending.wait`).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel, ValidationError

from framework.config.models import RunConfig
from framework.registry import CONTROLLERS, PluginError, Registry, default_registry
from framework.telemetry import MailboxClient, MailboxError


class CommandError(Exception):
    """A request that cannot be sent; ``status`` is the HTTP status to return."""

    status = 422

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class InvalidCommand(CommandError):
    status = 422


class LoopUnavailable(CommandError):
    status = 503


@dataclass(frozen=True)
class Tunable:
    name: str
    kind: str            # "number" | "integer"
    minimum: float | None
    maximum: float | None
    exclusive_minimum: float | None
    exclusive_maximum: float | None
    description: str


@dataclass(frozen=True)
class CandidateInfo:
    type: str
    params: dict[str, Any]
    tunables: tuple[Tunable, ...]


@dataclass
class Pending:
    id: str
    cmd: str
    who: str
    args: dict[str, Any]
    sent_wall_ns: int
    status: str = "sent"          # sent | applied | rejected | unanswered
    detail: str = ""
    answered_tick: int | None = None
    done: threading.Event = field(default_factory=threading.Event)
    _wakers: list[Callable[[], None]] = field(default_factory=list, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def finish(self) -> None:
        """Mark the command answered (or given up on) and wake every :meth:`wait`."""
        with self._lock:
            self.done.set()
            wakers, self._wakers = self._wakers, []
        for wake in wakers:
            wake()

    async def wait(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for :meth:`finish`, on the event loop: a waiting request
        holds no worker thread (before, each held one of the shared pool's few threads for
        up to 5 s, and a handful of waiting viewers delayed an operator's reset)."""
        loop = asyncio.get_running_loop()
        woken = asyncio.Event()

        def wake() -> None:
            with contextlib.suppress(RuntimeError):  # the event loop closed (server shutdown)
                loop.call_soon_threadsafe(woken.set)

        with self._lock:
            if self.done.is_set():
                return
            self._wakers.append(wake)
        try:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(woken.wait(), timeout_s)
        finally:
            with self._lock, contextlib.suppress(ValueError):
                self._wakers.remove(wake)


def _tunables(model: type[BaseModel]) -> tuple[Tunable, ...]:
    schema = model.model_json_schema()
    out = []
    for name, prop in schema.get("properties", {}).items():
        kind = prop.get("type")
        if kind not in ("number", "integer"):
            continue
        bounded = ("minimum" in prop or "exclusiveMinimum" in prop) and (
            "maximum" in prop or "exclusiveMaximum" in prop)
        if not (prop.get("tunable") or bounded):
            continue  # an unbounded number is not safe to change live
        out.append(Tunable(name, kind, prop.get("minimum"), prop.get("maximum"),
                           prop.get("exclusiveMinimum"), prop.get("exclusiveMaximum"),
                           prop.get("description", "")))
    return tuple(out)


class CommandService:
    """Validates, sends and tracks commands. Thread-safe."""

    def __init__(self, config: RunConfig, registry: Registry | None = None,
                 wall_ns: Callable[[], int] = time.time_ns) -> None:
        self.config = config
        self._registry = registry or default_registry()
        self._wall_ns = wall_ns
        self._mailbox = MailboxClient(config.telemetry.name)
        self._pending: dict[str, Pending] = {}
        self._order: list[str] = []
        self._lock = threading.Lock()
        self._params: dict[tuple[str, str], dict[str, Any]] = {}
        self._models: dict[str, type[BaseModel] | None] = {}
        self.answer_timeout_ns = int(config.dashboard.command_answer_timeout_s * 1e9)
        # one thread, first in first out: commands reach the mailbox in the order submitted
        self._sender = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="command-sender")

    # -- what may be asked -------------------------------------------------
    def slots(self) -> list[str]:
        return list(self.config.controllers.slots)

    def candidates(self, slot: str) -> list[CandidateInfo]:
        spec = self._slot(slot)
        out = []
        for cand in spec.candidates():
            model = self._model(cand.type)
            params = self._current_params(slot, cand.type, cand.params, model)
            out.append(CandidateInfo(cand.type, params, _tunables(model) if model else ()))
        return out

    def _slot(self, slot: str) -> Any:
        slots = self.config.controllers.slots
        if slot not in slots:
            known = ", ".join(slots) or "none"
            raise InvalidCommand(f"unknown controller slot '{slot}' (configured: {known})")
        return slots[slot]

    def _model(self, type_name: str) -> type[BaseModel] | None:
        if type_name not in self._models:
            try:
                plugin = self._registry.load(CONTROLLERS, type_name)
            except PluginError:
                self._models[type_name] = None
            else:
                model = getattr(plugin, "Config", None)
                ok = isinstance(model, type) and issubclass(model, BaseModel)
                self._models[type_name] = model if ok else None
        return self._models[type_name]

    def _current_params(self, slot: str, type_name: str, configured: dict[str, Any],
                        model: type[BaseModel] | None) -> dict[str, Any]:
        known = {**configured, **self._params.get((slot, type_name), {})}
        if model is None:
            return known
        try:
            return model.model_validate(known).model_dump(mode="json")
        except ValidationError:
            return known

    def validate_swap(self, slot: str, type_name: str) -> None:
        allowed = [c.type for c in self._slot(slot).candidates()]
        if type_name not in allowed:
            raise InvalidCommand(f"controller '{type_name}' is not configured for slot '{slot}' "
                                 f"(allowed: {', '.join(allowed)})")

    def validate_params(self, slot: str, type_name: str, params: dict[str, Any]) -> dict[str, Any]:
        """Return the params to send; raise :class:`InvalidCommand` naming each bad field."""
        if not params:
            raise InvalidCommand("params: at least one gain is required")
        self.validate_swap(slot, type_name)
        model = self._model(type_name)
        if model is None:
            raise InvalidCommand(f"controller '{type_name}' has no loadable Config: gains cannot be checked")
        tunable = {t.name for t in _tunables(model)}
        refused = sorted(set(params) - tunable)
        if refused:
            names = ", ".join(sorted(tunable)) or "none"
            raise InvalidCommand(f"params: {', '.join(refused)} not live-tunable for '{type_name}' "
                                 f"(tunable: {names})")
        configured = next(c.params for c in self._slot(slot).candidates() if c.type == type_name)
        merged = {**self._current_params(slot, type_name, configured, None), **params}
        try:
            model.model_validate(merged)
        except ValidationError as exc:
            reasons = "; ".join(f"params.{'.'.join(str(p) for p in e['loc'])}: {e['msg']}"
                                for e in exc.errors())
            raise InvalidCommand(reasons) from exc
        return dict(params)

    # -- sending and tracking ----------------------------------------------
    def submit(self, cmd: str, who: str, track: dict[str, Any] | None = None,
               **args: Any) -> concurrent.futures.Future[Pending]:
        """Queue :meth:`send` for the sender thread, in call order (call it where the request
        is accepted, on the event loop). A send may wait for room in a full queue
        (``MailboxClient.retry_s``); the commands behind it wait their turn, as they would in
        the loop's own queue."""
        return self._sender.submit(self.send, cmd, who, track, **args)

    def send(self, cmd: str, who: str, track: dict[str, Any] | None = None,
             **args: Any) -> Pending:
        """Send ``cmd`` with ``args``; ``track`` is kept with the record only."""
        # tracked before it is sent: the loop may answer, and the frame pump see the answer,
        # before this thread runs again after the send (before, such an answer matched no
        # command and the command read "unanswered")
        cid = uuid.uuid4().hex[:12]
        pending = Pending(cid, cmd, who, {**args, **(track or {})}, self._wall_ns())
        with self._lock:
            self._pending[cid] = pending
            self._order.append(cid)
            while len(self._order) > 500:
                self._pending.pop(self._order.pop(0), None)
        try:
            self._mailbox.send(cmd, who=who, id=cid, **args)
        except MailboxError as exc:
            with self._lock:
                self._pending.pop(cid, None)
                with contextlib.suppress(ValueError):
                    self._order.remove(cid)
            raise LoopUnavailable(f"control loop not reachable: {exc}") from exc
        return pending

    def observe(self, events: tuple[dict[str, Any], ...] | list[dict[str, Any]]) -> list[Pending]:
        """Match the loop's answers (from the event ring) to pending commands;
        returns the commands answered now."""
        now = self._wall_ns()
        answered: list[Pending] = []
        with self._lock:
            # an "unanswered" command still takes a late answer: a gain change is answered
            # after its build, which may outlast the answer timeout
            open_ids = [cid for cid in self._order if self._pending[cid].status in ("sent", "unanswered")]
            for event in events:
                kind = event["kind"]
                if kind not in ("command_applied", "command_rejected"):
                    continue
                for cid in open_ids:
                    pending = self._pending[cid]
                    if pending.status in ("sent", "unanswered") and event.get("ref") == cid:
                        self._answer(pending, kind, event)
                        answered.append(pending)
            for cid in open_ids:
                pending = self._pending[cid]
                if pending.status == "sent" and now - pending.sent_wall_ns > self.answer_timeout_ns:
                    pending.status = "unanswered"
                    pending.finish()
        return answered

    def _answer(self, pending: Pending, kind: str, event: dict[str, Any]) -> None:
        pending.status = "applied" if kind == "command_applied" else "rejected"
        pending.detail = event["detail"]
        pending.answered_tick = int(event["tick_seq"])
        if pending.status == "applied" and pending.cmd == "set_params":
            key = (str(pending.args["slot"]), str(pending.args.get("type", "")))
            self._params.setdefault(key, {}).update(pending.args["params"])
        pending.finish()

    def get(self, cid: str) -> Pending | None:
        with self._lock:
            return self._pending.get(cid)

    def close(self) -> None:
        self._sender.shutdown(wait=True, cancel_futures=True)  # the send in progress ends first
        self._mailbox.close()
