"""FastAPI dependencies: the app's runtime, bearer-token auth, and the request's id and deadline.

Auth parses `Authorization` as RFC 6750 says: the scheme `Bearer` (case-insensitive, RFC 7235), exactly one
space, then one b64token and nothing else (no second space, no trailing space); the token is compared in
constant time (`hmac.compare_digest`). Two `Authorization` headers are a malformed request (400), never "the
first one wins". With no token configured every route is open. The health probes never
depend on it; the documentation (/docs, /redoc, /openapi.json) does unless `docs_public`.
Deadlines are `time.monotonic()` seconds counted from the request's arrival (set by the service middleware).
The dependencies are `async def` because they only read headers: FastAPI would run plain `def` ones on a
thread, a hop each, on every request.
"""

from __future__ import annotations

import hmac
import math
import re

from fastapi import Request

from planner_service.server.errors import InvalidInput, MalformedRequest, Unauthorized
from planner_service.server.settings import B64TOKEN

TIMEOUT_HEADER = "x-request-timeout-ms"
_BEARER = re.compile(rf"[Bb][Ee][Aa][Rr][Ee][Rr] ({B64TOKEN})")  # RFC 6750 section 2.1 credentials
# ASCII decimal only: float() also takes "1_000", "\xa012" and other Unicode digits and spaces
_MS = re.compile(r"(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


async def get_runtime(request: Request):
    return request.app.state.runtime


async def require_token(request: Request) -> None:
    token = request.app.state.runtime.settings.api_token
    if token is None:
        return
    if sum(name == b"authorization" for name, _ in request.scope["headers"]) > 1:
        raise MalformedRequest("more than one Authorization header", field="Authorization")
    match = _BEARER.fullmatch(request.headers.get("authorization", ""))
    expected = token.get_secret_value().encode()
    # compare_digest on bytes of any length is constant-time in the secret; the header's syntax is not secret.
    given = match.group(1).encode() if match else b""
    if not (hmac.compare_digest(given, expected) and match):
        raise Unauthorized()


async def require_docs_token(request: Request) -> None:
    """/docs, /redoc and /openapi.json: the API's token, unless the operator made the documentation public."""
    if not request.app.state.runtime.settings.docs_public:
        await require_token(request)


async def request_id(request: Request) -> str:
    return request.scope["state"]["request_id"]


def deadline(request: Request, header_timeout_ms: float | None, body_timeout_ms: float | None) -> float:
    """Monotonic deadline: the stricter of the header and the body field, else the server default. Either one over
    the server's limit is refused, even when the other is stricter (nothing a client sent is ignored). The server
    works to `response_margin_ms` before it, so the answer (plan or 503) reaches the client by the deadline."""
    settings = request.app.state.runtime.settings
    for field, t in (("X-Request-Timeout-Ms", header_timeout_ms), ("timeout_ms", body_timeout_ms)):
        if t is not None and t > settings.max_timeout_ms:
            raise InvalidInput(f"timeout {t:g} ms is over the server's {settings.max_timeout_ms:g} ms limit",
                               field=field)
    asked = [t for t in (header_timeout_ms, body_timeout_ms) if t is not None]
    timeout_ms = min(asked) if asked else settings.default_timeout_ms
    return request.scope["state"]["t_arrival"] + (timeout_ms - settings.response_margin_ms) / 1e3


async def header_timeout_ms(request: Request) -> float | None:
    """X-Request-Timeout-Ms, checked before the body is read."""
    raw = request.headers.get(TIMEOUT_HEADER)
    if raw is None:
        return None
    value = float(raw) if _MS.fullmatch(raw) else math.nan
    if not (math.isfinite(value) and value > 0):
        raise MalformedRequest(f"header X-Request-Timeout-Ms must be a positive number of milliseconds, got {raw!r}",
                               field="X-Request-Timeout-Ms")
    return value
