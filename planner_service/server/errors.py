"""The service's domain errors and the one place that maps them to HTTP answers.

Every error answer is JSON `{"error": {"code": ..., "message": ...}}` (plus `field`/`camera`/`frame` when the
error is about one input); under `/v2` (Open Inference Protocol) it is `{"error": "<message>"}` as that protocol
says. A traceback goes to the log, never to the client. `reason` is the low-cardinality label of
`planner_request_failures_total`: one per status code and cause (metrics.FAILURE_REASONS), so a 400 never
counts as a 422.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger(__name__)


class ServiceError(Exception):
    status = 500
    code = "internal"
    reason = "internal"

    def __init__(self, message: str, *, code: str | None = None, headers: dict[str, str] | None = None, **detail):
        super().__init__(message)
        self.message = message
        self.code = code or self.code
        self.headers = headers or {}
        self.detail = {k: v for k, v in detail.items() if v is not None}  # field / camera / frame


class MalformedRequest(ServiceError):
    """The body could not be read as the declared content type (bad JSON, multipart, base64, image bytes)."""

    status, code, reason = 400, "malformed_request", "malformed_request"


class InvalidInput(ServiceError):
    """Well-formed but invalid: missing/extra fields, out-of-range values, wrong camera set, tiny image."""

    status, code, reason = 422, "invalid_input", "invalid_input"


class Unauthorized(ServiceError):
    status, code, reason = 401, "unauthorized", "unauthorized"

    def __init__(self, message: str = "missing or wrong bearer token"):
        super().__init__(message, headers={"WWW-Authenticate": "Bearer"})


class PayloadTooLarge(ServiceError):
    status, code, reason = 413, "payload_too_large", "payload_too_large"


class UnsupportedMediaType(ServiceError):
    status, code, reason = 415, "unsupported_media_type", "unsupported_media_type"


class NotFound(ServiceError):
    status, code, reason = 404, "not_found", "not_found"


class OutOfOrder(ServiceError):
    """A streaming frame whose timestamp is not after the vehicle's last one."""

    status, code, reason = 409, "out_of_order", "out_of_order"


class QueueFull(ServiceError):
    status, code, reason = 503, "queue_full", "queue_full"


class SessionLimit(ServiceError):
    status, code, reason = 503, "session_limit", "session_limit"


class DeadlineError(ServiceError):
    """A 503 about the request's deadline; `stage` says where the request was when it was refused (the label of
    `planner_deadline_exceeded_total`, never in the body)."""

    status, stage = 503, "admission"

    def __init__(self, message: str, stage: str | None = None, headers: dict[str, str] | None = None):
        super().__init__(message, headers=headers)
        self.stage = stage or self.stage


class DeadlineExpired(DeadlineError):
    """The deadline passed at `stage`: upload, decode, queue, vis_enc, prefix or step."""

    code, reason = "deadline", "deadline"

    def __init__(self, message: str = "Request timeout expired", stage: str = "queue", headers=None):
        super().__init__(message, stage, headers)


class DeadlineUnmeetable(DeadlineError):
    """Admission: the measured service time and the work ahead say the deadline cannot be met."""

    code, reason = "deadline_unmeetable", "admission"


class Busy(ServiceError):
    """A per-server cost budget is spent (bodies in flight, decode backlog): refused at once, never queued."""

    status, code, reason = 503, "busy", "busy"


class ClientGone(ServiceError):
    """The client disconnected; the answer goes nowhere (499, as nginx logs it)."""

    status, code, reason = 499, "client_closed_request", "cancelled"

    def __init__(self, message: str = "the client closed the connection"):
        super().__init__(message)


class NotReady(ServiceError):
    status, code, reason = 503, "not_ready", "not_ready"


def error_body(code: str, message: str, path: str = "", **detail) -> dict:
    if path == "/v2" or path.startswith("/v2/"):
        return {"error": message}  # Open Inference Protocol error body
    return {"error": {"code": code, "message": message, **detail}}


def error_response(exc: ServiceError, path: str = "") -> JSONResponse:
    return JSONResponse(error_body(exc.code, exc.message, path, **exc.detail), status_code=exc.status,
                        headers=exc.headers)


def _request_id(request: Request) -> str:
    return request.scope.get("state", {}).get("request_id", "-")  # the middleware's; the access log line's too


def install_error_handlers(app: FastAPI) -> None:
    async def on_service_error(request: Request, exc: ServiceError) -> JSONResponse:
        request.state.failure_reason = exc.reason
        if isinstance(exc, DeadlineError):
            request.state.deadline_stage = exc.stage
        if exc.status >= 500 and exc.reason == "internal":
            log.error("internal error on %s (request_id=%s): %s", request.url.path, _request_id(request), exc.message)
        return error_response(exc, request.url.path)

    async def on_validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        request.state.failure_reason = "invalid_input"
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"])
        return JSONResponse(error_body("invalid_input", f"{field}: {first['msg']}", request.url.path, field=field),
                            status_code=422)

    async def on_http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return JSONResponse(error_body(code, str(exc.detail), request.url.path), status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))

    async def on_unexpected(request: Request, exc: Exception) -> JSONResponse:
        request.state.failure_reason = "internal"
        log.exception("unhandled error on %s %s (request_id=%s)", request.method, request.url.path, _request_id(request))
        return JSONResponse(error_body("internal", "internal server error", request.url.path), status_code=500)

    app.add_exception_handler(ServiceError, on_service_error)
    app.add_exception_handler(RequestValidationError, on_validation_error)
    app.add_exception_handler(StarletteHTTPException, on_http_error)
    app.add_exception_handler(Exception, on_unexpected)
