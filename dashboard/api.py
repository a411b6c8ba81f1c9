"""The FastAPI app: REST API, ``/ws/telemetry``, the pages and the viser relay.

Every route but ``POST /api/login`` and the login page needs a principal:
a bearer token (``Authorization: Bearer ...``) or the session cookie set by
login. Errors: 401 no or bad credentials, 403 role too low or a foreign
``Origin`` (:mod:`dashboard.guard`), 422 bad input, 409 no control loop to take
the command, 429/503 login rate limit. All have ``{"detail": "..."}``.
"""


import asyncio
import contextlib
import math
import time
from importlib import resources
from typing import Annotated, Any

from fastapi import Depends, FastAPI, HTTPException, Query, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from fastapi.security import APIKeyCookie, HTTPAuthorizationCredentials, HTTPBearer
from starlette.websockets import WebSocketDisconnect

from dashboard import relay
from dashboard.auth import SESSION_COOKIE, Principal, Role
from dashboard.commands import CommandError, Pending
from dashboard.guard import Guard
from dashboard.schemas import (
    CandidateModel,
    CommandStatus,
    ErrorBody,
    LoginRequest,
    LoginResponse,
    MarkRequest,
    ParamsRequest,
    SlotInfo,
    StateBody,
    SwapRequest,
    TrialMetaRequest,
    TunableInfo,
    WhoAmI,
)
from dashboard.server import Dashboard
from dashboard.state import active_controllers, blinded_slot, state_dict
from dashboard.stream import StreamEncoder, StreamError, parse_fields

_bearer = HTTPBearer(auto_error=False, description="token from dashboard.users or the environment")
_cookie = APIKeyCookie(name=SESSION_COOKIE, auto_error=False, description="set by POST /api/login")

Responses = dict[int | str, dict[str, Any]]
R401: Responses = {401: {"model": ErrorBody, "description": "missing or invalid credentials"}}
R403: Responses = {403: {"model": ErrorBody, "description": "the caller's role may not do this"}}
R409: Responses = {409: {"model": ErrorBody, "description": "no control loop is taking commands"}}
R422: Responses = {422: {"model": ErrorBody, "description": "invalid input (the detail names the field)"}}
VIEWER: Responses = {**R401, **R422}
OPERATOR: Responses = {**R401, **R403, **R422, **R409}
WaitQuery = Annotated[float, Query(ge=0.0, le=5.0, description="wait this long for the loop's answer")]


def _page(name: str) -> str:
    return resources.files("dashboard").joinpath("static", name).read_text()


def _unauthorized(detail: str) -> HTTPException:
    return HTTPException(401, detail, headers={"WWW-Authenticate": "Bearer"})


def create_app(dash: Dashboard) -> FastAPI:
    app = FastAPI(title="Prosthesis trial dashboard", version="1", docs_url=None, redoc_url=None,
                  openapi_url=None, description=__doc__)
    app.state.dash = dash
    app.add_middleware(Guard, allowed_origins=dash.config.dashboard.allowed_origins)

    async def principal(request: Request,
                        bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
                        session: Annotated[str | None, Depends(_cookie)]) -> Principal:
        return resolve(request, bearer.credentials if bearer else None, session)

    def resolve(request: Request, token: str | None, session: str | None) -> Principal:
        if token is not None:
            found = dash.auth.from_token(token)
            if found is None:
                raise _unauthorized("invalid bearer token")
            return found
        if session:
            found = dash.auth.from_session(session)
            if found is None:
                raise _unauthorized("session expired or unknown: log in again")
            return found
        raise _unauthorized("authentication required: bearer token or session cookie")

    def role(needed: Role) -> Any:
        async def check(who: Annotated[Principal, Depends(principal)]) -> Principal:
            if not who.may(needed):
                raise HTTPException(403, f"{who.role} '{who.name}' may not do this: needs {needed}")
            return who
        return check

    Viewer = Annotated[Principal, Depends(role("viewer"))]
    Operator = Annotated[Principal, Depends(role("operator"))]

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err.get("loc", ()) if p != "body")
            parts.append(f"{loc}: {err.get('msg', 'invalid')}" if loc else str(err.get("msg")))
        return JSONResponse({"detail": "; ".join(parts) or "invalid request"}, status_code=422)

    @app.exception_handler(CommandError)
    async def _refused(_: Request, exc: CommandError) -> JSONResponse:
        status = 409 if exc.status == 503 else exc.status
        return JSONResponse({"detail": exc.message}, status_code=status)

    async def send(who: Principal, cmd: str, wait_s: float, track: dict[str, Any] | None = None,
                   **args: Any) -> CommandStatus:
        if cmd == "estop":  # its own socket, never full behind other commands: sent at once
            pending = dash.commands.send(cmd, who.who, track=track, **args)
        else:
            # a full queue is retried (MailboxClient.RETRY_S) with sleeps: in the command
            # sender's own thread (not the shared pool), so a flood of requests waiting for
            # room never stops the server (and the e-stop), and commands keep their order
            pending = await asyncio.wrap_future(dash.commands.submit(cmd, who.who, track=track, **args))
        if wait_s > 0:
            await pending.wait(wait_s)
        return _status(pending)

    # -- session -------------------------------------------------------------
    @app.post("/api/login", response_model=LoginResponse, tags=["auth"], responses={
        **VIEWER, 429: {"model": ErrorBody, "description": "too many failed logins (Retry-After)"},
        503: {"model": ErrorBody, "description": "too many password checks in progress"}})
    async def login(body: LoginRequest, request: Request, response: Response) -> LoginResponse:
        """Log in with a bearer token or a password; sets the HttpOnly session cookie
        (the session id is never in the body). Failed logins are limited per client
        address and per user name (429 with Retry-After); password checks in flight
        are bounded (503 at once beyond that)."""
        limiter = dash.auth.logins
        address = request.client.host if request.client else "unknown"
        name = body.username
        wait = limiter.retry_after(address, name)
        if wait > 0:
            after = str(max(1, math.ceil(wait)))
            raise HTTPException(429, f"too many failed logins from {address}"
                                f"{f' or for {name!r}' if name else ''}: try again in {after} s",
                                headers={"Retry-After": after})
        if body.token is not None:
            who = dash.auth.from_token(body.token)
        else:
            assert name is not None and body.password is not None
            if not limiter.checks.acquire(blocking=False):
                raise HTTPException(503, "too many password checks in progress: try again",
                                    headers={"Retry-After": "1"})
            try:
                who = await asyncio.to_thread(dash.auth.from_password, name, body.password)
            finally:
                limiter.checks.release()
        if who is None:
            limiter.failed(address, name)
            raise _unauthorized("wrong credentials")
        limiter.succeeded(name)
        sid = dash.auth.open_session(who)
        response.set_cookie(SESSION_COOKIE, sid, httponly=True, samesite="strict",
                            max_age=int(dash.config.dashboard.session_ttl_s), path="/")
        return LoginResponse(name=who.name, role=who.role)

    @app.post("/api/logout", status_code=204, responses=R401, tags=["auth"])
    async def logout(who: Viewer, session: Annotated[str | None, Depends(_cookie)]) -> Response:
        if session:
            dash.auth.close_session(session)
        response = Response(status_code=204)
        response.delete_cookie(SESSION_COOKIE, path="/")
        return response

    @app.get("/api/whoami", response_model=WhoAmI, responses=R401, tags=["auth"])
    async def whoami(who: Viewer) -> WhoAmI:
        return WhoAmI(name=who.name, role=who.role)

    # -- reading -------------------------------------------------------------
    @app.get("/api/state", response_model=StateBody, responses=R401, tags=["state"])
    async def get_state(who: Viewer) -> dict[str, Any]:
        """Loop status and health, the latest tick, active controllers, devices, trial, events."""
        return state_dict(dash.source.frame, dash.config, dash.trial_meta)

    @app.get("/api/events", responses=VIEWER, tags=["state"])
    async def get_events(who: Viewer, since: Annotated[int, Query(ge=0, le=2**62)] = 0,
                         limit: Annotated[int, Query(ge=1, le=200)] = 100) -> list[dict[str, Any]]:
        """Recent events of the record (operator commands with who sent them, safety actions)."""
        events = [e for e in dash.source.frame.events if e["seq"] >= since]
        return events[-limit:]

    @app.get("/api/controllers", response_model=list[SlotInfo], responses=R401, tags=["controllers"])
    async def get_controllers(who: Viewer) -> list[SlotInfo]:
        """Each slot's active controller and the controllers configured for it, with gains."""
        active = active_controllers(dash.source.frame, dash.config)
        out = []
        hidden = blinded_slot(dash.config)
        for slot in dash.commands.slots():
            cands = [] if slot == hidden else [  # a blinded block's controller is neither named nor changed
                CandidateModel(type=c.type, params=c.params,
                               tunables=[TunableInfo(**vars(t)) for t in c.tunables])
                for c in dash.commands.candidates(slot)]
            out.append(SlotInfo(slot=slot, active=active[slot]["type"],
                                fallback_active=active[slot]["fallback_active"],
                                standby_for=active[slot]["standby_for"], candidates=cands))
        return out

    @app.get("/api/commands/{command_id}", response_model=CommandStatus,
             responses={**VIEWER, 404: {"model": ErrorBody, "description": "unknown command id"}},
             tags=["commands"])
    async def get_command(who: Viewer, command_id: str) -> CommandStatus:
        pending = dash.commands.get(command_id)
        if pending is None:
            raise HTTPException(404, f"no command with id '{command_id}'")
        return _status(pending)

    # -- commands --------------------------------------------------------------
    @app.post("/api/estop", status_code=202, response_model=CommandStatus,
              responses={**VIEWER, **R409}, tags=["safety"])
    async def estop(who: Viewer, wait_s: WaitQuery = 0.0) -> CommandStatus:
        """Latch the e-stop (any role). Only an operator's reset clears it."""
        return await send(who, "estop", wait_s)

    @app.post("/api/estop/reset", status_code=202, response_model=CommandStatus,
              responses=OPERATOR, tags=["safety"])
    async def estop_reset(who: Operator, wait_s: WaitQuery = 0.0) -> CommandStatus:
        return await send(who, "reset", wait_s)

    @app.post("/api/controllers/{slot}", status_code=202, response_model=CommandStatus,
              responses=OPERATOR, tags=["controllers"])
    async def swap(who: Operator, slot: str, body: SwapRequest,
                   wait_s: WaitQuery = 0.0) -> CommandStatus:
        """Swap the slot's controller to one configured for it; applied at the next safe point."""
        _refuse_blinded(dash, slot)
        dash.commands.validate_swap(slot, body.type)
        return await send(who, "swap", wait_s, slot=slot, type=body.type)

    @app.post("/api/controllers/{slot}/params", status_code=202, response_model=CommandStatus,
              responses=OPERATOR, tags=["controllers"])
    async def set_params(who: Operator, slot: str, body: ParamsRequest,
                         wait_s: WaitQuery = 0.0) -> CommandStatus:
        """Change gains of the slot's active controller within its Config's bounds."""
        _refuse_blinded(dash, slot)
        dash.commands.validate_swap(slot, slot_type := _active_type(dash, slot))
        params = dash.commands.validate_params(slot, slot_type, dict(body.params))
        # the type goes to the loop too: if the slot was swapped since the page looked, the
        # loop refuses gains that were checked against another controller's bounds
        return await send(who, "set_params", wait_s, slot=slot, params=params, type=slot_type)

    @app.post("/api/trial/start", status_code=202, response_model=CommandStatus,
              responses=OPERATOR, tags=["trial"])
    async def trial_start(who: Operator, wait_s: WaitQuery = 0.0) -> CommandStatus:
        return await send(who, "trial_start", wait_s)

    @app.post("/api/trial/stop", status_code=202, response_model=CommandStatus,
              responses=OPERATOR, tags=["trial"])
    async def trial_stop(who: Operator, wait_s: WaitQuery = 0.0) -> CommandStatus:
        return await send(who, "trial_stop", wait_s)

    @app.post("/api/trial/mark", status_code=202, response_model=CommandStatus,
              responses={**VIEWER, **R409}, tags=["trial"])
    async def trial_mark(who: Viewer, body: MarkRequest, wait_s: WaitQuery = 0.0) -> CommandStatus:
        """Mark an event in the record with a note (any role)."""
        return await send(who, "mark", wait_s, note=body.note)

    @app.put("/api/trial/meta", status_code=202, response_model=CommandStatus,
             responses=OPERATOR, tags=["trial"])
    async def trial_meta(who: Operator, body: TrialMetaRequest,
                         wait_s: WaitQuery = 0.0) -> CommandStatus:
        """Edit subject and trial metadata (recorded as an event)."""
        return await send(who, "trial_meta", wait_s, fields=body.model_dump(exclude_none=True))

    # -- schema, pages, streams -------------------------------------------------
    @app.get("/openapi.json", include_in_schema=False)
    async def openapi(who: Viewer) -> JSONResponse:
        return JSONResponse(app.openapi())

    @app.get("/login", include_in_schema=False)
    async def login_page() -> HTMLResponse:
        return HTMLResponse(_page("login.html"))

    @app.get("/", include_in_schema=False, response_model=None)
    async def index(request: Request) -> Response:
        sid = request.cookies.get(SESSION_COOKIE)
        if not sid or dash.auth.from_session(sid) is None:
            return RedirectResponse("/login", status_code=303)
        return HTMLResponse(_page("index.html"))

    streams = {"open": 0}  # telemetry streams being served (the event loop's own counter)

    @app.websocket("/ws/telemetry")
    async def telemetry(ws: WebSocket, format: str = "msgpack", hz: str = "",
                        fields: str = "") -> None:
        # ``?token=`` never gets here: the guard refuses credentials in URLs.
        await ws.accept()
        header = ws.headers.get("authorization", "")
        bearer = header[7:] if header.lower().startswith("bearer ") else None
        try:
            resolve(ws, bearer, ws.cookies.get(SESSION_COOKIE))  # type: ignore[arg-type]
        except HTTPException as exc:
            await ws.close(code=4401, reason=str(exc.detail))
            return
        publish_hz = dash.config.dashboard.publish_hz
        try:
            rate = parse_hz(hz)
            enc = StreamEncoder(parse_fields(fields), format,
                                min(rate, publish_hz) if rate else publish_hz)
        except StreamError as exc:
            await ws.close(code=4422, reason=str(exc))
            return
        # each stream encodes every frame for its client: unbounded, any viewer's connections
        # could take the CPU of the process that serves the e-stop (the event loop is one thread)
        if streams["open"] >= MAX_STREAMS:
            await ws.close(code=4429, reason=f"{MAX_STREAMS} telemetry streams are open: close one first")
            return
        streams["open"] += 1
        try:
            await _stream(ws, dash, enc)
        finally:
            streams["open"] -= 1

    relay.install(app, dash, resolve)
    from dashboard import clinic  # subjects, history, comparison, per-step metrics, study

    clinic.install(app, dash, Viewer, Operator)

    @app.get("/history", include_in_schema=False, response_model=None)
    async def history_page(request: Request) -> Response:
        sid = request.cookies.get(SESSION_COOKIE)
        if not sid or dash.auth.from_session(sid) is None:
            return RedirectResponse("/login", status_code=303)
        return HTMLResponse(_page("history.html"))

    return app


HZ_MIN, HZ_MAX = 0.1, 1000.0
#: telemetry streams served at once (a clinic has a few screens; the bound is far above that)
MAX_STREAMS = 32


def parse_hz(text: str) -> float | None:
    """``?hz=``: empty = the dashboard's publish rate; else a number in [0.1, 1000]
    (rates above ``publish_hz`` are served at ``publish_hz``)."""
    if text == "":
        return None
    try:
        value = float(text)
    except ValueError:
        raise StreamError(f"hz must be a number, got {text[:40]!r}") from None
    if not (HZ_MIN <= value <= HZ_MAX):  # also false for NaN
        raise StreamError(f"hz must be between {HZ_MIN} and {HZ_MAX:g}, got {text[:40]!r}")
    return value


def _refuse_blinded(dash: Dashboard, slot: str) -> None:
    if slot == blinded_slot(dash.config):
        raise HTTPException(409, f"blinded study block (code {dash.config.trial.study_code}): the {slot} "
                                 f"controller is hidden and fixed until the block ends")


def _active_type(dash: Dashboard, slot: str) -> str:
    if slot not in dash.config.controllers.slots:
        dash.commands.validate_swap(slot, "")  # raises naming the configured slots
    return str(active_controllers(dash.source.frame, dash.config)[slot]["type"])


def _status(pending: Pending) -> CommandStatus:
    return CommandStatus(id=pending.id, cmd=pending.cmd, who=pending.who,
                         status=pending.status,
                         detail=pending.detail, answered_tick=pending.answered_tick,
                         args=pending.args)


async def _stream(ws: WebSocket, dash: Dashboard, enc: StreamEncoder) -> None:
    period_ns = int(1e9 / enc.hz)
    last_sent_ns = 0
    after = 0
    held: list[dict[str, Any]] = []
    # The stream only sends, so a closed socket would go unnoticed while no frames arrive
    # (a stopped loop) and uvicorn's shutdown would wait on this task for ever: watch for
    # the disconnect (the client's, or the server's close on SIGTERM) beside the sends.
    closed = asyncio.create_task(_until_disconnect(ws))
    try:
        with contextlib.suppress(WebSocketDisconnect, RuntimeError):
            await _send(ws, enc.hello(dash.source.frame.metadata))
            while not closed.done():
                frame = await dash.hub.next(after)
                if frame is None:
                    continue
                after = frame.number
                now = time.monotonic_ns()
                if now - last_sent_ns < period_ns * 0.9:
                    held.extend(frame.new_events)  # decimated away, but events are never dropped
                    continue
                msg = enc.frame(frame, held)
                held = []
                if msg is not None:
                    last_sent_ns = now
                    await _send(ws, msg)
    finally:
        closed.cancel()
        with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
            await closed


async def _until_disconnect(ws: WebSocket) -> None:
    """Returns when the socket closes; what a client sends on the stream is ignored."""
    while (await ws.receive())["type"] != "websocket.disconnect":
        pass


async def _send(ws: WebSocket, msg: bytes | str) -> None:
    if isinstance(msg, bytes):
        await ws.send_bytes(msg)
    else:
        await ws.send_text(msg)
