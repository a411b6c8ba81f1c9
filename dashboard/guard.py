"""ASGI middleware in front of every route: Origin check, no tokens in URLs,
security headers.

* A state-changing request (POST, PUT, PATCH, DELETE) or a WebSocket handshake
  whose ``Origin`` is present and is not the dashboard's own origin (the
  scheme, address and port the connection came in on, with ``localhost`` /
  ``127.0.0.1`` / ``[::1]`` as names of a loopback address) nor one of
  ``dashboard.allowed_origins`` gets 403 naming the origin. SameSite cookies do
  not cover this: every port of 127.0.0.1 is the same site. The own origin is
  taken from the socket, never from the ``Host`` header, so a DNS-rebound name
  does not pass. No ``Origin`` (curl, scripts) passes: browsers always send it
  on these requests.
* ``?token=`` in any URL is refused (401): URLs land in logs, history and
  ``Referer``; credentials go in the ``Authorization`` header or the cookie.
* Every HTTP response carries a CSP with ``frame-ancestors 'none'`` (the viser
  client under ``/viewer/`` allows ``'self'``: the dashboard page frames it),
  ``X-Frame-Options``, ``nosniff`` and ``Referrer-Policy: no-referrer``. Inline
  scripts of the dashboard's own pages are allowed by their SHA-256, computed
  from the packaged files at start, so an injected script never runs.
"""

from __future__ import annotations

import base64
import hashlib
import json
import re
from collections.abc import Iterable
from importlib import resources
from urllib.parse import parse_qsl

from starlette.types import ASGIApp, Message, Receive, Scope, Send

STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
#: The largest request body the API takes: every body it has is a few hundred bytes (a login,
#: gains, a note). FastAPI reads and parses a body before any route's dependency (so before
#: authentication): without a bound, anyone who reaches the port could fill the dashboard's
#: memory or hold its event loop parsing, the process that serves the e-stop button.
MAX_BODY_BYTES = 64 * 1024
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
TOKEN_IN_URL = ("tokens in URLs are refused: send 'Authorization: Bearer <token>' "
                "or log in at /login for the session cookie")
VIEWER_PREFIX = "/viewer"
_SCRIPT = re.compile(r"<script(?![^>]*\bsrc=)[^>]*>(.*?)</script>", re.S | re.I)


def inline_script_hashes(pages: Iterable[str] | None = None) -> list[str]:
    """CSP source expressions for the inline scripts of the packaged pages."""
    if pages is None:
        static = resources.files("dashboard").joinpath("static")
        pages = [f.read_text() for f in static.iterdir() if f.name.endswith(".html")]
    out: set[str] = set()
    for text in pages:
        for body in _SCRIPT.findall(text):
            digest = base64.b64encode(hashlib.sha256(body.encode()).digest()).decode()
            out.add(f"'sha256-{digest}'")
    return sorted(out)


def page_csp(script_hashes: Iterable[str]) -> str:
    return "; ".join([
        "default-src 'self'", f"script-src 'self' {' '.join(script_hashes)}".rstrip(),
        "style-src 'self' 'unsafe-inline'", "img-src 'self' data: blob:",
        "connect-src 'self'", "frame-src 'self'", "object-src 'none'", "base-uri 'none'",
        "form-action 'self'", "frame-ancestors 'none'"])


#: viser's single-file client is one inline script that unpacks itself at run time (eval),
#: builds workers from blobs and sets inline styles; it is served as shipped, so its policy
#: only keeps every fetch and socket same-origin.
VIEWER_CSP = "; ".join([
    "default-src 'self'", "script-src 'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval' blob:",
    "worker-src 'self' blob:", "style-src 'self' 'unsafe-inline'", "img-src 'self' data: blob:",
    "font-src 'self' data:", "connect-src 'self' data: blob:", "object-src 'none'",
    "base-uri 'none'", "frame-ancestors 'self'"])


def _origin(scheme: str, host: str, port: int) -> str:
    default = {"http": 80, "https": 443, "ws": 80, "wss": 443}.get(scheme)
    web = {"ws": "http", "wss": "https"}.get(scheme, scheme)
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"{web}://{host}" if port == default else f"{web}://{host}:{port}"


def own_origins(scope: Scope, allowed: Iterable[str] = ()) -> set[str]:
    """The origins a browser shows for this dashboard on this connection."""
    out = {o.rstrip("/").lower() for o in allowed}
    server = scope.get("server")
    if server is None:
        return out
    host, port = str(server[0]), int(server[1] or 0)
    scheme = str(scope.get("scheme", "http"))
    names = [host]
    if host in ("127.0.0.1", "::1", "localhost") or host.startswith("127."):
        names += list(LOOPBACK_NAMES)
    out.update(_origin(scheme, name, port).lower() for name in names)
    return out


class Guard:
    def __init__(self, app: ASGIApp, allowed_origins: Iterable[str] = (),
                 script_hashes: Iterable[str] | None = None) -> None:
        self.app = app
        self.allowed = tuple(allowed_origins)
        self.page_csp = page_csp(inline_script_hashes() if script_hashes is None else script_hashes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        if any(k == "token" for k, _ in parse_qsl(scope.get("query_string", b"").decode("latin-1"),
                                                    keep_blank_values=True)):
            await self._refuse(scope, receive, send, 401, TOKEN_IN_URL)
            return
        origin = headers.get("origin")
        checked = kind == "websocket" or scope.get("method", "GET") in STATE_CHANGING
        if checked and origin is not None:
            own = own_origins(scope, self.allowed)
            if origin.rstrip("/").lower() not in own:
                await self._refuse(scope, receive, send, 403,
                                   f"origin '{origin[:200]}' is not allowed: requests that change "
                                   f"state must come from {', '.join(sorted(own))} "
                                   "(or dashboard.allowed_origins)")
                return
        if kind == "websocket":
            await self.app(scope, receive, send)
            return
        # a declared length is checked before anything is read (the server's framing holds the
        # body to it); only a chunked body is read here, to its bound. The common request (a
        # length, or none) goes through untouched: no read ahead, no copy
        declared = headers.get("content-length", "").strip()
        too_large = declared.isdigit() and int(declared) > MAX_BODY_BYTES
        if not too_large and "transfer-encoding" in headers:
            body = await self._bounded_body(receive)
            too_large = body is None
            if body is not None:
                receive = _replay(body, receive)
        if too_large:
            await self._refuse(scope, receive, send, 413,
                               f"request body is larger than {MAX_BODY_BYTES} bytes: refused")
            return
        await self.app(scope, receive, self._with_headers(scope, send))

    @staticmethod
    async def _bounded_body(receive: Receive) -> bytes | None:
        """The whole (chunked) request body, or None once it is over the bound."""
        parts: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away: the app sees an empty body
                break
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > MAX_BODY_BYTES:
                return None
            parts.append(chunk)
            if not message.get("more_body", False):
                break
        return b"".join(parts)

    def _headers(self, scope: Scope) -> list[tuple[bytes, bytes]]:
        path = str(scope.get("path", ""))
        viewer = path == VIEWER_PREFIX or path.startswith(VIEWER_PREFIX + "/")
        return [(b"content-security-policy", (VIEWER_CSP if viewer else self.page_csp).encode()),
                (b"x-frame-options", b"SAMEORIGIN" if viewer else b"DENY"),
                (b"x-content-type-options", b"nosniff"),
                (b"referrer-policy", b"no-referrer")]

    def _with_headers(self, scope: Scope, send: Send) -> Send:
        extra = self._headers(scope)
        names = {k for k, _ in extra}

        async def wrapped(message: Message) -> None:
            if message["type"] == "http.response.start":
                kept = [(k, v) for k, v in message.get("headers", []) if k.lower() not in names]
                message = {**message, "headers": kept + extra}
            await send(message)
        return wrapped

    async def _refuse(self, scope: Scope, receive: Receive, send: Send, status: int,
                      detail: str) -> None:
        body = json.dumps({"detail": detail}).encode()
        head: list[tuple[bytes, bytes]] = [(b"content-type", b"application/json"),
                                           (b"content-length", str(len(body)).encode())]
        if status == 401:
            head.append((b"www-authenticate", b"Bearer"))
        if scope["type"] == "http":
            await send({"type": "http.response.start", "status": status,
                        "headers": head + self._headers(scope)})
            await send({"type": "http.response.body", "body": body})
            return
        await receive()  # websocket.connect
        if "websocket.http.response" in scope.get("extensions", {}):
            await send({"type": "websocket.http.response.start", "status": status, "headers": head})
            await send({"type": "websocket.http.response.body", "body": body})
        else:
            await send({"type": "websocket.close", "code": 4000 + status, "reason": detail[:120]})


def _replay(body: bytes, receive: Receive) -> Receive:
    """A ``receive`` that gives the app the body already read, then the connection's own."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()
    return replay
