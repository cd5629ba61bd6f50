"""ASGI middleware for Ray Serve's HTTP proxy: Ray's own failures answered in the service's error format.

Installed through Ray's proxy callback (`RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH=
planner_service.ray.proxy:middlewares`, set where the cluster starts: `planner-service serve --ray` sets it for the
cluster it starts, deploy/ names it for `ray start` and KubeRay). Every answer of the app carries the
`X-Planner-Replica` header (replica.py); an answer without it comes from Ray itself:
- the replica died with the request in flight: Ray's proxy answers a bare 500 (or nothing). That request is
  answered 503 `not_ready` with `Retry-After`, a retry goes to a live replica;
- Ray refused it (backpressure, no replicas, a timeout in the proxy): its 5xx becomes the same 503 JSON error.
The health probes (`/v2/health/...`) wait at most `PROBE_TIMEOUT_S` for a replica: with none running they answer
503 instead of hanging in the router's queue, so `/v2/health/ready` through the proxy is 200 only when a ready
replica answered it. Ray's request-id middleware and the app both set `X-Request-ID`; only the first is kept.
Knows nothing of the model; `error_body` is the app's.
"""

from __future__ import annotations

import asyncio
import json

from starlette.middleware import Middleware

from planner_service.server.errors import error_body

REPLICA_HEADER = b"x-planner-replica"
PROBE_TIMEOUT_S = 2.0
RETRY_AFTER_S = 1


def middlewares() -> list[Middleware]:
    """Ray's proxy callback: the middlewares its HTTP proxy wraps around routing."""
    return [Middleware(ReplicaLossMiddleware)]


class ReplicaLossMiddleware:
    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        path = scope["path"]
        state = {"started": False, "swallow": False}

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                headers, seen = [], False
                for key, value in message.get("headers", []):
                    if key.lower() == b"x-request-id":
                        if seen:
                            continue
                        seen = True
                    headers.append((key, value))
                from_app = any(k.lower() == REPLICA_HEADER for k, _ in headers)
                if not from_app and message["status"] >= 500:
                    state["swallow"] = True  # Ray's text body is replaced by the service's JSON error
                    await _unavailable(send, path, f"{message['status']} from the serving layer")
                    state["started"] = True
                    return
                message = {**message, "headers": headers}
                state["started"] = True
            elif message["type"] == "http.response.body" and state["swallow"]:
                return
            await send(message)

        try:
            if path.startswith("/v2/health/"):
                await asyncio.wait_for(self.app(scope, receive, send_wrapper), PROBE_TIMEOUT_S)
            else:
                await self.app(scope, receive, send_wrapper)
        except asyncio.TimeoutError:
            if not state["started"]:
                await _unavailable(send, path, "no replica answered")
            return
        if not state["started"]:  # Ray's proxy sent nothing: the replica died mid-request
            await _unavailable(send, path, "the replica serving this request stopped")


async def _unavailable(send, path: str, why: str) -> None:
    """503 + Retry-After; a health probe gets its own body shape (`ready`/`live` false, status `no_replica`)."""
    if path.startswith("/v2/health/"):
        body = {path.rsplit("/", 1)[-1]: False, "status": "no_replica"}
    else:
        body = error_body("not_ready", f"{why}; retry (another replica will serve it)", path)
    await _send_json(send, 503, body, [(b"retry-after", str(RETRY_AFTER_S).encode())])


async def _send_json(send, status: int, body: dict, headers=()) -> None:
    data = json.dumps(body).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode()),
                            *headers]})
    await send({"type": "http.response.body", "body": data})
