"""Serves the viser client through the public port, after checking auth.

viser binds 127.0.0.1 on an internal port and answers only requests that carry
the per-process secret (:data:`SECRET_HEADER`), which only this
relay sends: its port is no way around the checks here. Its client computes its WebSocket
address from the page address, so the page at ``/viewer/`` connects to
``/viewer``: this module proxies that page (and any asset) and relays the
WebSocket both ways. Browser-to-viser messages that could act (GUI widget
updates, share-URL requests, file uploads) are dropped, whatever the role:
the viser panel shows data only and every action goes through the REST API.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import urllib.error
import urllib.request
from collections.abc import Callable
from typing import Any

import msgpack
import websockets
from fastapi import FastAPI, HTTPException, Request, WebSocket
from fastapi.responses import RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect

from dashboard.auth import SESSION_COOKIE, Principal

log = logging.getLogger(__name__)

#: Message types from the browser that the relay never forwards.
BLOCKED_PREFIXES: tuple[str, ...] = ("Gui", "ShareUrl", "FileTransfer", "GetRenderResponse")
MAX_MESSAGE = 50 * 1024 * 1024
#: Header carrying ``LiveView.secret`` from the relay to viser (checked in dashboard/scene.py).
SECRET_HEADER = "X-Dashboard-Relay-Secret"


def blocked(raw: bytes) -> bool:
    """True for a browser message the relay must drop (or cannot parse)."""
    try:
        message = msgpack.unpackb(raw, raw=False, strict_map_key=False)
    except Exception:
        return True
    kind = message.get("type") if isinstance(message, dict) else None
    return not isinstance(kind, str) or kind.startswith(BLOCKED_PREFIXES)


def _fetch(port: int, path: str, secret: str) -> tuple[int, bytes, str]:
    url = f"http://127.0.0.1:{port}/{path}"
    request = urllib.request.Request(url, headers={SECRET_HEADER: secret})
    try:
        with urllib.request.urlopen(request, timeout=5.0) as resp:  # fixed local URL
            return int(resp.status), resp.read(), resp.headers.get("Content-Type", "text/html")
    except urllib.error.HTTPError as exc:
        return int(exc.code), b"not found", "text/plain"


def install(app: FastAPI, dash: Any,
            resolve: Callable[[Any, str | None, str | None], Principal]) -> None:
    cache: dict[str, tuple[int, bytes, str]] = {}

    def who(request: Any) -> Principal:
        # ``?token=`` never gets here: the guard refuses credentials in URLs.
        header = request.headers.get("authorization", "")
        bearer = header[7:] if header.lower().startswith("bearer ") else None
        return resolve(request, bearer, request.cookies.get(SESSION_COOKIE))

    @app.get("/viewer", include_in_schema=False)
    async def viewer_redirect(request: Request) -> RedirectResponse:
        query = f"?{request.url.query}" if request.url.query else ""
        return RedirectResponse(f"/viewer/{query}", status_code=307)

    @app.get("/viewer/{path:path}", include_in_schema=False, response_model=None)
    async def viewer_asset(request: Request, path: str = "") -> Response:
        who(request)
        port = dash.viser_port
        if port is None:
            raise HTTPException(404, "the live view is disabled in this dashboard")
        if any(seg == ".." for seg in path.split("/")):
            raise HTTPException(404, "not found")
        if path not in cache:
            result = await asyncio.to_thread(_fetch, port, path, dash.view.secret)
            if result[0] != 200:
                raise HTTPException(404, "not found")
            cache[path] = result
        _, body, ctype = cache[path]
        return Response(body, media_type=ctype.split(";")[0], headers={"Cache-Control": "no-store"})

    @app.websocket("/viewer")
    async def viewer_socket(ws: WebSocket) -> None:
        try:
            who(ws)
        except HTTPException as exc:
            await ws.close(code=4401, reason=str(exc.detail))
            return
        port = dash.viser_port
        if port is None:
            await ws.close(code=4404, reason="live view disabled")
            return
        offered = [p for p in ws.scope.get("subprotocols", []) if p.startswith("viser-v")]
        try:
            upstream = await websockets.connect(
                f"ws://127.0.0.1:{port}/", subprotocols=offered or None,
                additional_headers={SECRET_HEADER: dash.view.secret},
                max_size=MAX_MESSAGE, compression=None, open_timeout=5.0)
        except (OSError, websockets.WebSocketException) as exc:
            await ws.close(code=1011, reason=f"live view unavailable: {exc}"[:120])
            return
        await ws.accept(subprotocol=upstream.subprotocol)
        await _pump(ws, upstream)


async def _pump(ws: WebSocket, upstream: Any) -> None:
    async def down() -> None:
        async for message in upstream:
            if isinstance(message, bytes):
                await ws.send_bytes(message)
            else:
                await ws.send_text(message)

    async def up() -> None:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                return
            raw = message.get("bytes")
            if raw is not None and not blocked(raw):
                await upstream.send(raw)

    tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        with contextlib.suppress(Exception):
            await asyncio.gather(*tasks, return_exceptions=True)
        with contextlib.suppress(Exception):
            await upstream.close()
        with contextlib.suppress(Exception, WebSocketDisconnect):
            await ws.close()
