"""One planner replica on Ray Serve: the service's own app (`create_app`), its worker and planner, in a Serve actor.

Every HTTP request reaching the replica is served by the same FastAPI app as the single-process server: the same
routes, auth, validation, deadlines, admission, sessions and metrics. This module only adds what a fleet needs:
- **Ready before traffic.** Ray runs the app's lifespan at replica start-up; the lifespan's loader thread loads
  and hash-verifies the checkpoint, warms up and runs the self-check. `ReplicaApp` holds back the lifespan's
  "startup complete" until the runtime is ready (or answers "startup failed", and Ray starts another replica), so
  Ray routes nothing to a replica before its readiness would say 200. `check_health` (Ray's periodic health
  check) is the same readiness: a replica whose runtime is not ready (or draining) is replaced.
- **Drain.** When Ray stops a replica (scale-down, redeploy, `serve.delete`) it first takes it out of routing
  and waits for its ongoing requests (in-flight and queued plans; `graceful_shutdown_timeout_s`), then runs the
  lifespan's end: readiness 503, the worker finishes its queue and stops, as on SIGTERM.
- **Where it was served.** Every answer carries `X-Planner-Replica: <replica id>`; the proxy middleware uses its
  absence to tell Ray's own failures from the app's answers, and clients and tests see which replica served.
- **Metrics.** `/metrics` answers every replica's series, labelled `replica` (metrics.py).
"""

from __future__ import annotations

import asyncio
import logging
import time

from ray import serve
from ray.serve.config import RequestRouterConfig

from planner_service.ray import binding
from planner_service.ray.metrics import HUB_TIMEOUT_S, fresh, merge, stale_after_s
from planner_service.ray.proxy import REPLICA_HEADER
from planner_service.ray.router import VehicleAffinityRouter
from planner_service.server.app import create_app
from planner_service.server.settings import Settings

log = logging.getLogger(__name__)

_STARTING = ("loading", "warming")


class ReplicaApp:
    """The service app as Ray runs it: start-up gated on readiness, the replica header, merged /metrics."""

    def __init__(self, app, name: str, hub=None, push_s: float = 5.0):
        self.app, self.rt, self.name = app, app.state.runtime, name
        self.hub, self.push_s, self.stale_s = hub, push_s, stale_after_s(push_s)
        self.others: dict[str, tuple[float, bytes]] = {}  # other replica -> (monotonic time of its push, text)
        self._pusher: asyncio.Task | None = None

    async def __call__(self, scope, receive, send):
        if scope["type"] == "lifespan":
            return await self.app(scope, receive, self._lifespan_send(send))
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        mark = (REPLICA_HEADER, self.name.encode())
        held = {} if scope["path"] == "/metrics" else None  # a 200 /metrics answer: start held until merged

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), mark]}
                if held is not None and message["status"] == 200:
                    held.update(start=message, body=b"")
                    return
            elif held and message["type"] == "http.response.body":
                held["body"] += message.get("body", b"")
                if message.get("more_body"):
                    return
                body = await asyncio.to_thread(merge, {self.name: held["body"], **fresh(self.others, self.stale_s, time.monotonic())})  # off the loop
                headers = [(k, v) for k, v in held["start"]["headers"] if k.lower() != b"content-length"]
                await send({**held["start"], "headers": [*headers, (b"content-length", str(len(body)).encode())]})
                message = {"type": "http.response.body", "body": body}
            await send(message)

        await self.app(scope, receive, send_wrapper)

    def _lifespan_send(self, send):
        async def lifespan_send(message):
            if message["type"] == "lifespan.startup.complete":
                while self.rt.status in _STARTING:  # the loader thread: load, verify, warm up, self-check
                    await asyncio.sleep(0.05)
                if self.rt.status != "ready":
                    message = {"type": "lifespan.startup.failed",
                               "message": f"planner start-up ended {self.rt.status} (the replica log says why)"}
                elif self.hub is not None:
                    self._pusher = asyncio.get_running_loop().create_task(self._push_metrics())
            elif message["type"] in ("lifespan.shutdown.complete", "lifespan.shutdown.failed"):
                await self._stop_pushing()
            await send(message)

        return lifespan_send

    async def _push_metrics(self) -> None:
        while True:
            try:
                others = await asyncio.wait_for(self.hub.exchange.remote(self.name, self.rt.metrics.render()),
                                                HUB_TIMEOUT_S)
                now = time.monotonic()
                self.others = {n: (now - age, text) for n, (age, text) in others.items()}
            except Exception:  # noqa: BLE001 - metrics never take the replica down; the next push retries
                log.warning("metrics push to the hub failed", exc_info=True)
            await asyncio.sleep(self.push_s)

    async def _stop_pushing(self) -> None:
        if self._pusher is None:
            return
        self._pusher.cancel()
        self._pusher = None
        try:
            await asyncio.wait_for(self.hub.forget.remote(self.name), HUB_TIMEOUT_S)
        except Exception as e:  # noqa: BLE001 - the hub is going too (an application delete stops both at once)
            log.info("the metrics hub did not take this replica's goodbye (%s); its series leave every scrape "
                     "within %.1f s anyway", type(e).__name__, self.stale_s)


@serve.deployment(
    name="planner",
    max_ongoing_requests=32,  # beyond the app's own queue: the app answers overload (503) itself, quickly
    health_check_period_s=5,
    health_check_timeout_s=10,
    graceful_shutdown_wait_loop_s=0.5,
    graceful_shutdown_timeout_s=35,  # > drain_timeout_s (30): in-flight and queued plans finish
    request_router_config=RequestRouterConfig(request_router_class=VehicleAffinityRouter),  # deploy.py sets its ttl
)
@serve.ingress()
class PlannerReplica:
    """A Serve replica serving `create_app(Settings(**settings))`; `hub` is the MetricsHub's handle."""

    def __init__(self, settings: dict, hub=None, metrics_push_s: float = 5.0):
        binding.bind_replica_grpc_to_node()  # before Serve starts this replica's gRPC server
        self.name = serve.get_replica_context().replica_id.unique_id
        app = create_app(Settings(**settings))
        self.runtime = app.state.runtime
        self.asgi = ReplicaApp(app, self.name, hub, metrics_push_s)

    def __serve_build_asgi_app__(self):
        return self.asgi

    def check_health(self) -> None:
        status = self.runtime.status
        if status not in ("ready", "draining"):
            raise RuntimeError(f"planner replica {self.name} is {status}")
