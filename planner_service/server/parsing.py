"""Request bodies -> a validated request model plus the raw image bytes of each part.

Two body forms carry the same content:
- `multipart/form-data`: a part `request` holding the JSON request, then one part per image whose name is its
  key (`{camera}_{t}` for /v1/plan, `{camera}` for streaming);
- `application/json`: the request fields plus `images: {key: base64}`.
`read_body` enforces the size limit while the bytes stream in (a chunked body has no Content-Length) and the
request's deadline while it waits for them (a stalled upload is answered 503 at the deadline and its connection
closed, never held); `split_body` is CPU work and runs on a worker thread, never on the event loop. A multipart
body may hold at most `max_parts` parts with at most `max_part_header_bytes` of headers each: the parser stops
at the first part over the limit (413), so a body of many tiny parts costs no more than its first few. JSON is
refused by its count of values before it is parsed (`check_json_values`, 413): pydantic builds the whole JSON
tree before any length check (400,000 ego states took ~450 MB and 4 s to reach the 422). Errors name the field
(`request.ego_states.2.velocity.0`, `images.front_3`, part `rear_1`), and nothing a client sent is dropped:
an unknown part or field is an error.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import re
import time

from pydantic import BaseModel, ValidationError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect, Request

from planner_service.server.errors import (
    DeadlineExpired, InvalidInput, MalformedRequest, PayloadTooLarge, UnsupportedMediaType)

JSON_PART = "request"
CLOSE = {"Connection": "close"}  # the body was not read to its end: the connection cannot carry another request
MAX_BOUNDARY = 70  # RFC 2046 section 5.1.1: a multipart boundary is 1 to 70 characters
MAX_JSON_VALUES = 4096  # values in a /v1 request's JSON: a plan needs about 100 (images as base64 strings)
_DECIMAL = re.compile(rb"[0-9]{1,19}")  # a length header: ASCII digits (str.isdigit takes "\xb2", int refuses it)


def header_int(raw: str | bytes | None) -> int | None:
    """A length header's value as an int, or None when it is absent or not 1-19 ASCII decimal digits."""
    if raw is None:
        return None
    raw = raw.encode("latin-1", "replace") if isinstance(raw, str) else raw  # starlette decodes headers so
    return int(raw) if _DECIMAL.fullmatch(raw) else None


def check_json_values(raw: bytes, cap: int, field: str | None = None) -> None:
    """Refuse JSON that may hold more than `cap` values, before anything parses it. Every value but the first
    follows a ',', '[' or '{', so their count bounds the values at C speed (base64 strings hold none of them)."""
    n = raw.count(b",") + raw.count(b"[") + raw.count(b"{") + 1
    if n > cap:
        where = f"part {field!r}" if field else "the JSON"
        raise PayloadTooLarge(f"{where} may hold {n:,d} JSON values (its ',', '[' and '{{' bytes), more than the "
                              f"{cap:,d} a request may hold", field=field)


async def read_body(request: Request, limit: int, deadline: float = float("inf")) -> bytes:
    """The whole body, refusing more than `limit` bytes as they arrive (Content-Length is checked earlier) and
    answering `DeadlineExpired(stage="upload")` when the body is not complete by `deadline` (monotonic)."""
    chunks, size = [], 0
    stream = request.stream().__aiter__()
    try:
        while True:
            try:
                chunk = await asyncio.wait_for(stream.__anext__(), deadline - time.monotonic())
            except StopAsyncIteration:
                break
            except TimeoutError:
                raise DeadlineExpired(stage="upload", headers=CLOSE) from None
            size += len(chunk)
            if size > limit:
                raise PayloadTooLarge(f"request body exceeds the {limit}-byte limit", headers=CLOSE)
            chunks.append(chunk)
    except ClientDisconnect:
        raise MalformedRequest("the client disconnected before sending the whole body") from None
    return b"".join(chunks)


def split_body(content_type: str, body: bytes, multipart_model: type[BaseModel], json_model: type[BaseModel],
               max_parts: int = 32, max_part_header_bytes: int = 2048) -> tuple[BaseModel, dict[str, bytes]]:
    """(request model, {image key: bytes}) from a multipart or JSON body."""
    ctype, options = parse_options_header(content_type)
    if ctype == b"multipart/form-data":
        parts = _multipart_parts(body, options.get(b"boundary"), max_parts, max_part_header_bytes)
        if JSON_PART not in parts:
            raise InvalidInput(f"multipart body has no '{JSON_PART}' part with the JSON request", field=JSON_PART)
        req = _validate(multipart_model, parts.pop(JSON_PART), prefix=JSON_PART)
        return req, parts
    if ctype == b"application/json":
        req = _validate(json_model, body, prefix="")
        images = {}
        for key, text in req.images.items():
            try:
                images[key] = base64.b64decode(text, validate=True)
            except (binascii.Error, ValueError):
                raise MalformedRequest(f"images.{key} is not valid base64", field=f"images.{key}") from None
        return req, images
    raise UnsupportedMediaType(f"content type must be multipart/form-data or application/json, "
                               f"got {content_type or 'none'!r}")


def _validate(model: type[BaseModel], raw: bytes, prefix: str) -> BaseModel:
    check_json_values(raw, MAX_JSON_VALUES, prefix or None)
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        if err["type"] == "json_invalid":
            raise MalformedRequest(f"{prefix or 'body'} is not valid JSON: {err['msg']}", field=prefix or None) from None
        def where(e) -> str:
            return ".".join(str(p) for p in (prefix, *e["loc"]) if p != "")

        # Every problem at once (a missing field and an unknown one), the first one's field as `field`.
        message = "; ".join(f"{where(e)}: {e['msg']}" for e in exc.errors())
        raise InvalidInput(message, field=where(err)) from None


def _multipart_parts(body: bytes, boundary: bytes | None, max_parts: int, max_header_bytes: int) -> dict[str, bytes]:
    if not boundary:
        raise MalformedRequest("multipart content type has no boundary")
    if len(boundary) > MAX_BOUNDARY:  # python-multipart's own limit (256) raised before any part was read
        raise MalformedRequest(f"multipart boundary of {len(boundary)} bytes: RFC 2046 allows 1 to {MAX_BOUNDARY}",
                               field="Content-Type")
    parts: dict[str, bytes] = {}
    current: dict = {}
    count = [0]

    def on_part_begin():
        count[0] += 1
        if count[0] > max_parts:
            raise PayloadTooLarge(f"multipart body has more than {max_parts} parts")
        current.clear()
        current.update(headers={}, field=b"", value=b"", data=[], header_bytes=0)

    def header_bytes(n):
        current["header_bytes"] += n
        if current["header_bytes"] > max_header_bytes:
            raise PayloadTooLarge(f"multipart part {count[0]} has more than {max_header_bytes} bytes of headers")

    def on_header_field(data, start, end):
        header_bytes(end - start)
        current["field"] += data[start:end]

    def on_header_value(data, start, end):
        header_bytes(end - start)
        current["value"] += data[start:end]

    def on_header_end():
        current["headers"][current["field"].lower()] = current["value"]
        current["field"], current["value"] = b"", b""

    def on_part_data(data, start, end):
        current["data"].append(data[start:end])

    def on_part_end():
        _, opts = parse_options_header(current["headers"].get(b"content-disposition", b""))
        name = opts.get(b"name")
        if name is None:
            raise MalformedRequest("a multipart part has no name in its Content-Disposition")
        name = name.decode("utf-8", "replace")
        if name in parts:
            raise InvalidInput(f"part '{name}' appears more than once", field=name)
        parts[name] = b"".join(current["data"])

    ended = []
    try:
        parser = MultipartParser(boundary, {
            "on_end": lambda: ended.append(True), "on_part_begin": on_part_begin, "on_header_field": on_header_field,
            "on_header_value": on_header_value, "on_header_end": on_header_end, "on_part_data": on_part_data,
            "on_part_end": on_part_end,
        })
        parser.write(body)
        parser.finalize()
    except (MalformedRequest, InvalidInput, PayloadTooLarge):
        raise
    except Exception as exc:  # noqa: BLE001 - python-multipart raises several parse error types
        raise MalformedRequest(f"malformed multipart body: {exc.args[0] if exc.args else exc}") from None
    if not ended:
        raise MalformedRequest("multipart body ends before its closing boundary (truncated?)")
    return parts
