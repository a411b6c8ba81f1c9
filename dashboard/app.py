"""Builds and serves the dashboard on its one public port."""

from __future__ import annotations

import logging

import uvicorn

from dashboard.api import create_app
from dashboard.server import Dashboard
from framework.config.models import RunConfig

log = logging.getLogger(__name__)


def serve(config: RunConfig) -> None:
    """Run until SIGTERM/SIGINT (uvicorn handles both and shuts down cleanly)."""
    dash_cfg = config.dashboard
    if dash_cfg.host != "127.0.0.1":
        log.warning("dashboard bound to %s: reachable beyond this machine", dash_cfg.host)
    dash = Dashboard(config)
    app = create_app(dash)
    dash.start()
    server = uvicorn.Server(uvicorn.Config(app, host=dash_cfg.host, port=dash_cfg.port,
                                           log_level="warning", ws="websockets-sansio",
                                           lifespan="off"))
    # viser's internal port is not printed: only the relay (with its secret) talks to it
    log.info("dashboard on http://%s:%d", dash_cfg.host, dash_cfg.port)
    try:
        server.run()
    finally:
        dash.stop()
