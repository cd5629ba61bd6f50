"""The service's two listeners: the API port and the health listener, one process, one event loop.

The health listener serves `/v2/health/live`, `/v2/health/ready` and `/metrics` (as Triton and KServe keep probes
and metrics apart from inference) with its own uvicorn server and its own small connection cap. The API port's
cap (`max_connections`) counts every connection, so a flood of idle or half-sent connections there answers each
new request 503, probes included; on the health listener the orchestrator and the scraper still get through.
The routes stay on the API port too. `ServiceServer` runs the health server beside the API's: it starts with it
(liveness answers while the checkpoint loads) and stops after the API's drain (readiness answers 503 draining
until the end); if it stops on its own, the API stops too. Both sockets are bound before either server starts,
so a port in use is a start-up failure (exit status 1), never a half-started service.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from contextlib import contextmanager

import uvicorn
from fastapi import Depends, FastAPI
from fastapi.responses import PlainTextResponse

from planner_service.server import routes
from planner_service.server.deps import require_token
from planner_service.server.errors import install_error_handlers
from planner_service.server.transport import uvicorn_config

HEALTH_MAX_CONNECTIONS = 64  # kubelet probes and a scraper or two; the health listener's own cap
HEALTH_SHUTDOWN_S = 1.0  # it stops once the API has drained: only a probe in flight is left to finish

log = logging.getLogger(__name__)


class StartupError(RuntimeError):
    """The service cannot start (a port in use, an address that does not exist here)."""


def bind(host: str, port: int, what: str) -> socket.socket:
    """A socket bound to host:port (0: a free port), as uvicorn's bind_socket does; StartupError naming `what`."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a restart does not wait out TIME_WAIT
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise StartupError(f"cannot listen on {host}:{port} for the {what}: {exc.strerror or exc}") from None
    return sock


def bind_listeners(settings) -> tuple[socket.socket, socket.socket | None]:
    """(API socket, health socket or None when `health_port` is off), both bound before anything starts."""
    api = bind(settings.host, settings.port, "API (port)")
    if settings.health_port is None:
        log.info("listening on http://%s (API; no health listener)", _address(api))
        return api, None
    try:
        health = bind(settings.health_host or settings.host, settings.health_port, "health listener (health_port)")
    except StartupError:
        api.close()
        raise
    log.info("listening on http://%s (API) and http://%s (health probes, metrics)", _address(api), _address(health))
    return api, health


def _address(sock: socket.socket) -> str:
    host, port = sock.getsockname()[:2]
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def create_health_app(runtime) -> FastAPI:
    """The health listener's app: the probes and /metrics of `runtime` (the API app's), nothing else. /metrics
    takes the API's bearer token, as on the API port; the probes never do."""
    app = FastAPI(title="planner_service health", docs_url=None, redoc_url=None, openapi_url=None)
    app.state.runtime = runtime
    install_error_handlers(app)
    app.include_router(routes.probes)
    app.add_api_route("/metrics", routes.metrics, methods=["GET"], response_class=PlainTextResponse,
                      dependencies=[Depends(require_token)])
    return app


def health_config(health_app, settings, **overrides) -> uvicorn.Config:
    """The API's transport limits with the health listener's own cap; no lifespan (the API app's runs the
    service)."""
    return uvicorn_config(health_app, settings, host=settings.health_host or settings.host, port=settings.health_port,
                          limit_concurrency=HEALTH_MAX_CONNECTIONS, lifespan="off",
                          timeout_graceful_shutdown=HEALTH_SHUTDOWN_S, **overrides)


class HealthServer(uvicorn.Server):
    """The health listener's server: signals are the API server's to handle."""

    @contextmanager
    def capture_signals(self):
        yield


class ServiceServer(uvicorn.Server):
    """The API's uvicorn server, with the health listener's (`health`, on `health_socket`) on the same loop."""

    def __init__(self, config: uvicorn.Config, health: uvicorn.Server | None = None,
                 health_socket: socket.socket | None = None):
        super().__init__(config)
        self.health, self.health_socket = health, health_socket

    async def serve(self, sockets=None) -> None:
        if self.health is None:
            return await super().serve(sockets)
        health = asyncio.create_task(self.health.serve(sockets=[self.health_socket]))
        health.add_done_callback(self._health_stopped)
        try:
            await super().serve(sockets)
        finally:
            self.health.should_exit = True
            await health

    def _health_stopped(self, task: asyncio.Task) -> None:
        if not self.health.should_exit:  # it ended on its own: the service stops rather than run unprobed
            exc = None if task.cancelled() else task.exception()
            log.error("the health listener stopped (%s); stopping the service", exc or "no error")
            self.should_exit = True
