"""The FastAPI app: `create_app(settings)` and `serve(settings)`; nothing happens at import time.

Start-up happens off the event loop on a loader thread, so liveness answers while a large checkpoint loads:
load (hash-verified, video branch stripped) -> warm-up plans -> self-check that the cached action path matches
the masked uncached forward on random inputs -> start the inference worker -> ready. Until then, and from
SIGTERM on, /v2/health/ready answers 503. Shutdown (uvicorn's graceful shutdown, then the lifespan's end)
lets in-flight requests finish, drains the worker's queue, then exits with status 0; with status 3 when the
drain timed out (requests were cut off or the worker did not finish), 1 when start-up failed (a port in use
included). The health listener (server/listeners.py) serves the probes and /metrics beside the API port.

The service middleware (pure ASGI, so it sees every request, errors included) stamps the arrival time and
request id, refuses a declared Content-Length that is not ASCII digits (400) or is over the limit (413) before
anything is parsed, counts responses by route template (`handler`), method (a made-up one as `other`) and
status, failures by reason and deadline refusals by stage, tracks in-flight requests, times every request by
route template and method, and writes its access log line (server/access.py).
"""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import os
import re
import signal
import statistics
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager, contextmanager
from typing import Callable

from fastapi import FastAPI
from starlette.routing import Match

from planner_service import __version__
from planner_service.allocator import retain_freed_memory
from planner_service.checkpoint import default_checkpoint_dir
from planner_service.planner import Planner
from planner_service.preprocess import DecodePool, decode_camera_set, decode_frames
from planner_service.responses import model_info
from planner_service.samples import sample_images
from planner_service.server import openapi as openapi_doc
from planner_service.server import routes
from planner_service.server.access import AccessLog
from planner_service.server.admission import Admission, ServiceTimes
from planner_service.server.errors import NotFound, NotReady, PayloadTooLarge, error_body, install_error_handlers
from planner_service.server.intake import BodyBudget
from planner_service.server.listeners import (HealthServer, ServiceServer, StartupError, bind_listeners,
                                              create_health_app, health_config)
from planner_service.server.metrics import UNMATCHED, Metrics
from planner_service.server.parsing import header_int
from planner_service.server.sessions import ArrivalOrder, SessionStore
from planner_service.server.settings import Settings
from planner_service.server.transport import uvicorn_config
from planner_service.server.worker import InferenceWorker

EXIT_DRAIN_TIMED_OUT = 3

log = logging.getLogger(__name__)

_REQUEST_ID = re.compile(r"^[\x21-\x7e]{1,128}$")  # printable ASCII, no spaces
# W3C Trace Context: version-trace_id-parent_id-flags, lowercase hex, ids not all zero (else ignored, as the spec says).
_TRACEPARENT = re.compile(r"^(?!ff)[0-9a-f]{2}-(?!0{32})([0-9a-f]{32})-(?!0{16})[0-9a-f]{16}-[0-9a-f]{2}$")


class Runtime:
    """What one app serves with (app.state.runtime): the planner, its worker, sessions, metrics, status."""

    def __init__(self, settings: Settings, planner_factory: Callable | None = None):
        self.settings = settings
        self.metrics = Metrics()
        self.status = "loading"  # loading -> warming -> ready -> draining; or failed
        self.planner = None
        self.worker: InferenceWorker | None = None
        self.sessions: SessionStore | None = None
        self.model_info: dict | None = None  # name, version, sha256, trained: every answer carries it
        self.card: dict | None = None  # the planner's whole model card (GET /v1/model)
        self.startup: dict = {}
        s, m = settings, self.metrics
        self.times = ServiceTimes(quantile=s.admission_quantile, error_quantile=s.admission_error_quantile)
        self.admission = Admission(self.times, enabled=s.admission, retry_after_s=s.retry_after_s)
        self.bodies = BodyBudget(s.max_inflight_body_bytes, s.max_inflight_bodies, s.retry_after_s, m)
        self.decode_pool = DecodePool(s.decode_threads, s.decode_backlog_images, s.max_inflight_decoded_bytes)
        self.parse_pool = ThreadPoolExecutor(s.max_inflight_bodies, thread_name_prefix="parse")
        self.order = ArrivalOrder()
        self._sample_jpeg: bytes | None = None  # the full-HD frame intake is timed on (`_measure_intake`)
        self.access = AccessLog(s.access_log, dropped=m.access_log_dropped)
        m.decode_pending.set_function(lambda: self.decode_pool.pending)
        m.ready.set_function(lambda: float(self.ready))
        for part, key in (("model", ("model", 1)), ("intake_plan", ("intake", "plan")),
                          ("intake_stream", ("intake", "stream"))):
            m.service_time.labels(part).set_function(lambda key=key: self.times.estimate(key))
        self.planner_factory = planner_factory or self._load_checkpoint
        self.on_fatal: Callable[[], None] | None = None  # serve() sets it to stop the process
        self.drained = True  # False once a drain cut work off (uvicorn cancelled requests, or the worker overran)

    @property
    def ready(self) -> bool:
        return self.status == "ready"

    def require_serving(self) -> None:
        if self.worker is None:
            raise NotReady(f"the planner is not ready ({self.status})",
                           headers={"Retry-After": str(self.settings.retry_after_s)})

    def require_model(self, name: str) -> None:
        self.require_serving()
        if name != self.model_info["name"]:
            raise NotFound(f"unknown model {name!r}; this server serves {self.model_info['name']!r}")

    def _load_checkpoint(self):
        path = self.settings.checkpoint or default_checkpoint_dir()
        s = self.settings
        log.info("loading checkpoint %s on %s (engine %s)", path, s.device, s.engine)
        return Planner.from_checkpoint(path, device=s.device, dtype=s.dtype, engine=s.engine,
                                       max_batch_size=s.max_batch_size, imagine=s.imagine)

    def load(self) -> None:
        """Loader thread: load, warm up, self-check, start the worker. Any failure marks the runtime failed."""
        s = self.settings
        try:
            t0 = time.monotonic()
            planner = self.planner_factory()
            self.startup["load_s"] = time.monotonic() - t0
            self.admission.shared_cores = planner.device.type == "cpu"  # decode and plan share the cores
            self.status = "warming"
            batch_sizes = tuple(sorted({1, s.max_batch_size}))
            self.startup["warmup_ms"] = planner.warm_up(s.warmup_iters, batch_sizes) if s.warmup_iters else []
            warm_ms = self.startup["warmup_ms"][1:s.warmup_iters]  # batch 1, the first (cold) run left out
            for ms in warm_ms:
                self.times.record(("model", 1), ms / 1e3)
            if warm_ms:
                self._check_default_deadline(statistics.median(warm_ms))
            if s.admission and s.warmup_iters:
                self._measure_intake(planner.cfg, warm_up=True)
            check = planner.self_check(s.self_check_tolerance)  # cached vs explicit mask; engine vs eager
            self.startup["self_check"] = check
            if not check["ok"]:
                raise RuntimeError(f"self-check failed: the deployed path ({check['engine']}) differs from the "
                                   f"masked reference by {check['max_rel_diff']:.3g} (relative) > "
                                   f"{check['tolerance']:g}")
            self.card = planner.card()
            self.model_info = model_info(self.card)
            self.metrics.set_model(**self.model_info)
            if planner.device.type == "cuda":
                self.metrics.watch_cuda(planner.device)
            self.sessions = SessionStore(planner.cfg.history, s.max_vehicles, s.session_ttl_s, s.session_max_gap_s)
            self.metrics.active_sessions.set_function(lambda: len(self.sessions))
            worker = InferenceWorker(planner, max_queue_size=s.max_queue_size, max_batch_size=s.max_batch_size,
                                     max_queue_delay_ms=s.max_queue_delay_ms, metrics=self.metrics,
                                     retry_after_s=s.retry_after_s, name=str(planner.device), times=self.times,
                                     admission=self.admission if s.admission else None,
                                     measure_intake=lambda: self._measure_intake(planner.cfg))
            self.planner = planner
            worker.start()
            self.worker = worker
            # Start-up's garbage collected, what is left (modules, the model) is left out of every later collection:
            # a full one walks ~200k start-up objects for 100+ ms, a pause of the event loop and probes with it.
            gc.collect()
            gc.freeze()
            if self.status == "warming":
                self.status = "ready"
            log.info("ready: %s (load %.1f s, warm-up %s ms, self-check rel diff %.2g)", json.dumps(self.model_info),
                     self.startup["load_s"], [round(x, 1) for x in self.startup["warmup_ms"]],
                     check["max_rel_diff"])
        except Exception:  # noqa: BLE001 - a failed start must be visible on the probes and stop the process
            log.exception("start-up failed")
            self.status = "failed"
            if self.on_fatal is not None:
                self.on_fatal()

    def _measure_intake(self, cfg, warm_up: bool = False) -> None:
        """Time the decode of a full-HD request of each endpoint, as its parse threads run it (at start-up the
        second of two runs, `warm_up`: the first warms the pool): until a client's intake is measured, admission counts this much (a lower
        bound: no upload, no parsing) instead of 0, which would admit the first request of each endpoint blind. The
        worker runs it again with its own timing plan (admission refused on old figures): only admitted requests
        measure their intake, so after a refusing spell the figures would otherwise never come down."""
        if self._sample_jpeg is None:  # drawn once: the worker's re-timing decodes the same bytes
            self._sample_jpeg = sample_images(history=1, cameras=cfg.cameras[:1], per_frame=False)[cfg.cameras[0]]
        jpeg = self._sample_jpeg  # ~250 KB
        args = routes.decode_args(self, None)
        runs = {"plan": lambda: decode_frames({f"{c}_{t}": jpeg for t in range(cfg.history) for c in cfg.cameras},
                                              cfg, **args),
                "stream": lambda: decode_camera_set(dict.fromkeys(cfg.cameras, jpeg), cfg, **args)}
        for endpoint, run in runs.items():
            if warm_up:
                run()
            t0 = time.monotonic()
            run()
            self.times.record(("intake", endpoint), time.monotonic() - t0)
        self.startup["intake_ms"] = {k: round(v * 1e3, 1) for k, v in self.times.snapshot().items()
                                     if k.startswith("intake")}

    def _check_default_deadline(self, plan_ms: float) -> None:
        """Say at start-up when one plan alone outlasts the default deadline (a slow device: float32 on an
        AVX2-only CPU): requests that name no longer deadline will all be refused."""
        s = self.settings
        fits = plan_ms + s.response_margin_ms <= s.default_timeout_ms
        self.startup["default_deadline_fits"] = fits
        if not fits:
            log.warning("one plan takes %.0f ms of model time here: more than default_timeout_ms (%.0f) less "
                        "response_margin_ms (%.0f), so every request that names no longer deadline "
                        "(X-Request-Timeout-Ms) will get 503", plan_ms, s.default_timeout_ms, s.response_margin_ms)

    def begin_drain(self) -> None:
        """SIGTERM: readiness 503 at once; queued and in-flight work still completes."""
        if self.status != "failed":
            self.status = "draining"

    def shutdown(self) -> None:
        self.begin_drain()
        if self.worker is not None and not self.worker.stop(self.settings.drain_timeout_s):
            log.error("inference worker did not drain within %.0f s", self.settings.drain_timeout_s)
            self.drained = False
        self.decode_pool.shutdown(wait=True, cancel_futures=True)
        self.parse_pool.shutdown(wait=True, cancel_futures=True)
        self.access.close()

    def describe(self) -> dict:
        self.require_serving()
        s = self.settings
        return {
            **self.card,
            "execution": {"engine": self.card["engine"], "max_batch_size": s.max_batch_size, "max_queue_size": s.max_queue_size,
                          "max_queue_delay_ms": s.max_queue_delay_ms, "default_timeout_ms": s.default_timeout_ms,
                          "admission": s.admission, "service_time_estimates_s": self.times.snapshot()},
            "startup": self.startup,
        }


def route_template(routes, scope) -> str:
    """The path template of the route serving `scope` (`/v1/vehicles/{vehicle_id}/plan`), never the raw path; a
    route matching the path but not the method counts as its template too (405). `unmatched` otherwise."""
    partial = None
    for route in _flat(routes):
        match, _ = route.matches(scope)
        if match is Match.FULL:
            return route.path
        if match is Match.PARTIAL and partial is None:
            partial = route.path
    return partial or UNMATCHED


def _flat(routes):
    for route in routes:
        if hasattr(route, "original_router"):  # FastAPI's included router (no prefixes here)
            yield from _flat(route.original_router.routes)
        else:
            yield route


class ServiceMiddleware:
    def __init__(self, app, runtime: Runtime, routes=()):
        self.app, self.rt, self.routes = app, runtime, routes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t_arrival = time.monotonic()
        path = scope["path"]
        headers = dict(scope["headers"])
        m, limit = self.rt.metrics, self.rt.settings.max_body_bytes
        if path.startswith("/v2/health/"):
            return await self.app(scope, receive, send)  # probes: not counted, never refused
        state = scope.setdefault("state", {})
        state["t_arrival"] = t_arrival
        rid = headers.get(b"x-request-id")
        rid = None if rid is None else rid.decode("latin-1")
        status = {}

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                message["headers"] = [*message.get("headers", []), (b"x-request-id", state["request_id"].encode())]
            await send(message)

        m.inflight.inc()
        try:
            if rid is not None and not _REQUEST_ID.match(rid):  # present but empty is malformed too
                state["request_id"] = uuid.uuid4().hex
                state["failure_reason"] = "malformed_request"
                return await _send_error(send_wrapper, path, 400, "malformed_request",
                                         "X-Request-ID must be 1-128 printable ASCII characters without spaces",
                                         field="X-Request-ID")
            state["request_id"] = rid or uuid.uuid4().hex
            declared = headers.get(b"content-length")
            size = header_int(declared)
            if declared is not None and size is None:  # h11 refuses it first; another server may not
                state["failure_reason"] = "malformed_request"
                return await _send_error(send_wrapper, path, 400, "malformed_request", "Content-Length must be "
                                         "1-19 ASCII digits", close=True, field="Content-Length")
            if size is not None and size > limit:
                state["failure_reason"] = "payload_too_large"
                return await _send_error(send_wrapper, path, 413, PayloadTooLarge.code,
                                         f"request body of {size} bytes exceeds the {limit}-byte limit", close=True)
            await self.app(scope, receive, send_wrapper)
        except asyncio.CancelledError:
            if self.rt.status == "draining":  # uvicorn's graceful shutdown timed out and cut this request off
                self.rt.drained = False
            raise
        finally:
            m.inflight.dec()
            code, elapsed = status.get("code", 500), time.monotonic() - t_arrival
            route = scope.get("route")
            handler = getattr(route, "path", None) or route_template(self.routes, scope)
            m.observe_request(handler, scope["method"], code, elapsed)
            reason = (state.get("failure_reason") or _reason(code)) if code >= 400 else None
            if reason is not None:
                m.failures.labels(reason).inc()
            if state.get("deadline_stage"):
                m.deadline_exceeded.labels(state["deadline_stage"]).inc()
            if self.rt.access.on:
                self._log_access(scope, headers, state, code, elapsed, reason)

    def _log_access(self, scope, headers, state, code: int, elapsed: float, reason: str | None) -> None:
        client = scope.get("client")
        raw_path = scope.get("raw_path") or scope["path"].encode()  # as sent: percent-encoded, no query
        trace = _TRACEPARENT.match(headers.get(b"traceparent", b"").decode("latin-1"))
        self.rt.access.record(request_id=state.get("request_id"), trace_id=trace and trace.group(1),
                              client=f"{client[0]}:{client[1]}" if client else None, method=scope["method"],
                              path=raw_path.decode("latin-1"), status=code, ms=elapsed * 1e3, reason=reason,
                              stage=state.get("deadline_stage"))


_REASONS = {400: "malformed_request", 401: "unauthorized", 404: "not_found", 405: "method_not_allowed",
            409: "out_of_order", 413: "payload_too_large", 415: "unsupported_media_type", 422: "invalid_input",
            499: "cancelled", 503: "not_ready"}


def _reason(code: int) -> str:
    """The failure reason of an answer no domain error named (routing, FastAPI's own refusals)."""
    return _REASONS.get(code) or ("internal" if code >= 500 else "invalid_input")


async def _send_error(send, path: str, status: int, code: str, message: str, close: bool = False,
                      **detail) -> None:
    """An error answer before the app saw the request. `close`: a body over the limit is not worth discarding, the
    connection closes (transport.py lingers so that the client reads this answer); otherwise the unread body is
    discarded as it arrives and the connection carries the next request."""
    body = json.dumps(error_body(code, message, path, **detail)).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status,
                "headers": headers + [(b"connection", b"close")] * close})
    await send({"type": "http.response.body", "body": body})


def create_app(settings: Settings | None = None, planner_factory: Callable | None = None) -> FastAPI:
    """The service app. `planner_factory()` -> Planner overrides loading `settings.checkpoint`."""
    retain_freed_memory()  # before the loader, worker and decode threads exist (planner_service.allocator)
    settings = settings or Settings()
    runtime = Runtime(settings, planner_factory)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        threading.Thread(target=runtime.load, name="planner-loader", daemon=True).start()
        yield
        await asyncio.to_thread(runtime.shutdown)

    app = FastAPI(title="planner_service", version=__version__, lifespan=lifespan,
                  description="SV-WAM surround-view driving planner", docs_url=None, redoc_url=None, openapi_url=None)
    app.state.runtime = runtime
    install_error_handlers(app)
    app.include_router(routes.api)
    app.include_router(routes.probes)
    app.include_router(routes.docs)
    app.add_middleware(ServiceMiddleware, runtime=runtime, routes=app.router.routes)

    def openapi() -> dict:
        if app.openapi_schema is None:
            doc = openapi_doc.build(app, runtime)
            if runtime.planner is None:
                return doc  # the checkpoint's sizes are not known yet: built again once they are
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi
    return app


def serve(settings: Settings) -> int:
    """Run the service until SIGTERM/SIGINT. Exit status: 0 after a clean drain, EXIT_DRAIN_TIMED_OUT (3) when the
    drain cut work off, 1 if start-up failed."""
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        api_socket, health_socket = bind_listeners(settings)
    except StartupError as exc:
        log.error("start-up failed: %s", exc)
        return 1
    app = create_app(settings)
    runtime = app.state.runtime

    class Server(ServiceServer):
        def handle_exit(self, sig, frame):
            runtime.begin_drain()  # readiness 503 before uvicorn stops accepting
            super().handle_exit(sig, frame)

        @contextmanager
        def capture_signals(self):
            """uvicorn's, without re-raising the signal at the end: a drained server exits by its status."""
            if threading.current_thread() is not threading.main_thread():
                yield
                return
            original = {sig: signal.signal(sig, self.handle_exit) for sig in (signal.SIGINT, signal.SIGTERM)}
            try:
                yield
            finally:
                for sig, handler in original.items():
                    signal.signal(sig, handler)

    health = None if health_socket is None else HealthServer(health_config(create_health_app(runtime), settings))
    server = Server(uvicorn_config(app, settings), health=health, health_socket=health_socket)
    runtime.on_fatal = lambda: setattr(server, "should_exit", True)
    try:
        server.run(sockets=[api_socket])
    except SystemExit as exc:  # uvicorn's start-up failure (its status 3 is this service's timed-out drain)
        log.error("start-up failed (uvicorn exit status %s)", exc.code)
        return 1
    if runtime.status == "failed":
        return 1
    if not runtime.drained:
        # The worker may still be inside torch: interpreter shutdown under a running native thread aborts the
        # process (SIGABRT), so a timed-out drain leaves at once with its own status.
        logging.shutdown()
        os._exit(EXIT_DRAIN_TIMED_OUT)
    return 0
