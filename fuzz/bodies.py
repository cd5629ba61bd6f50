"""Request bodies for the body fuzz targets, and the framing that puts the headers a client controls in front.

A body target's input is one line of headers, a newline, then the body: `"<route> <content-type>\\n<body>"` for
/v1 (route `plan` or `step`), `"<content-type>\\t<Inference-Header-Content-Length or ->\\n<body>"` for OIP, so
the fuzzer mutates the boundary, the media type and the binary header's length as well as the bytes.
`seeds(cfg)` are valid requests of every form (multipart and JSON for both /v1 routes, OIP JSON and binary with
ego_states or the raw fields) plus a few refused ones; their images are small hand-written JPEGs and PNGs at the
config's minimum size, so a valid seed is decoded end to end.
"""

from __future__ import annotations

import base64
import json
import re
import struct
from collections.abc import Iterator

from fuzz.forge import jpeg, png

BOUNDARY = "fuzzboundary7MA4YWxkTrZu0gW"
_FIELD_VALUE = re.compile(rb"[\t\x20-\x7e\x80-\xff]*")  # what h11 lets through in a header value
STATE = {"command": "straight", "velocity": [5.0, 0.1], "acceleration": [0.2, -0.1]}


def frame(head: str, body: bytes) -> bytes:
    return head.encode("latin-1") + b"\n" + body


def unframe(data: bytes) -> tuple[str, bytes] | None:
    """(header line, body); the line is at most 4 KB, decoded as latin-1 as HTTP header bytes are. None when
    the line holds a byte no HTTP header value can carry (CR, NUL, other controls): h11 refuses such a request
    with 400 before any route sees it."""
    line, sep, body = data[:4097].partition(b"\n")
    if not sep:
        return "", data
    if _FIELD_VALUE.fullmatch(line) is None:
        return None
    return line.decode("latin-1"), data[len(line) + 1:]


def images(cfg, keys: list[str]) -> dict[str, bytes]:
    """Small valid images, alternating JPEG and PNG."""
    w, h = cfg.resize_width, cfg.resize_height
    jpg, pn = jpeg(w, h), png(w, h)
    return {k: jpg if i % 2 == 0 else pn for i, k in enumerate(keys)}


def plan_keys(cfg) -> list[str]:
    return [f"{c}_{t}" for t in range(cfg.history) for c in cfg.cameras]


def plan_request(cfg, **extra) -> dict:
    return {"ego_states": [STATE] * cfg.history, "seed": 7, **extra}


def step_request(**extra) -> dict:
    return {"timestamp": 12.5, "ego_state": STATE, **extra}


def multipart(request: dict | bytes, parts: dict[str, bytes], boundary: str = BOUNDARY) -> bytes:
    out = bytearray()
    raw = request if isinstance(request, bytes) else json.dumps(request).encode()
    for name, data, ctype in [("request", raw, "application/json")] + [(k, v, "image/jpeg") for k, v in parts.items()]:
        out += (f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{name}\"\r\n"
                f"Content-Type: {ctype}\r\n\r\n").encode() + data + b"\r\n"
    return bytes(out + f"--{boundary}--\r\n".encode())


def json_body(request: dict, parts: dict[str, bytes]) -> bytes:
    return json.dumps({**request, "images": {k: base64.b64encode(v).decode() for k, v in parts.items()}}).encode()


def oip_inputs(cfg, blobs: list[bytes], raw_fields: bool = False, binary: bool = False) -> tuple[list, bytes]:
    """OIP `inputs` (and the binary section): images BYTES, ego states (or command/velocity/acceleration), seed."""
    n = cfg.history
    tensors = [("images", "BYTES", [len(blobs)], blobs)]
    if raw_fields:
        tensors += [("command", "BYTES", [n], [b"straight"] * n), ("velocity", "FP32", [n, 2], [5.0, 0.1] * n),
                    ("acceleration", "FP32", [n, 2], [0.2, -0.1] * n)]
    else:
        tensors.append(("ego_states", "FP32", [n, cfg.state_dim], [0, 1, 0, 0, 5.0, 0.1, 0.2, -0.1] * n))
    tensors.append(("seed", "INT64", [1], [7]))
    inputs, section = [], bytearray()
    for name, dtype, shape, values in tensors:
        entry = {"name": name, "datatype": dtype, "shape": shape}
        if binary:
            if dtype == "BYTES":
                blob = b"".join(struct.pack("<I", len(v)) + v for v in values)
            else:
                blob = struct.pack(f"<{len(values)}{'f' if dtype == 'FP32' else 'q'}", *values)
            entry["parameters"] = {"binary_data_size": len(blob)}
            section += blob
        elif dtype == "BYTES":
            entry["data"] = [base64.b64encode(v).decode() if name == "images" else v.decode() for v in values]
        else:
            entry["data"] = values
        inputs.append(entry)
    return inputs, bytes(section)


def oip_body(cfg, raw_fields: bool = False, binary: bool = False, **request) -> tuple[str, bytes]:
    """(framing header line, body) of an OIP inference request."""
    keys = [f"{c}_{t}" for c in cfg.cameras for t in range(cfg.history)]
    inputs, section = oip_inputs(cfg, list(images(cfg, keys).values()), raw_fields, binary)
    head = json.dumps({"id": "fuzz", "inputs": inputs, **request}).encode()
    if binary:
        return f"application/octet-stream\t{len(head)}", head + section
    return "application/json\t-", head


def seeds(cfg, kind: str) -> Iterator[tuple[str, bytes]]:
    """Framed seed inputs for the `multipart`, `json` or `oip` target."""
    mp = f"multipart/form-data; boundary={BOUNDARY}"
    step_keys = list(cfg.cameras)
    if kind == "multipart":
        yield "plan", frame(f"plan {mp}", multipart(plan_request(cfg), images(cfg, plan_keys(cfg))))
        yield "step", frame(f"step {mp}", multipart(step_request(), images(cfg, step_keys)))
        yield "plan-onehot", frame(f"plan {mp}", multipart(
            plan_request(cfg, ego_states=[{**STATE, "command": [0, 0, 1, 0]}] * cfg.history, timeout_ms=500.0),
            images(cfg, plan_keys(cfg))))
        yield "plan-quoted-boundary", frame(f'plan multipart/form-data; boundary="{BOUNDARY}"',
                                            multipart(plan_request(cfg), images(cfg, plan_keys(cfg))))
        yield "step-missing", frame(f"step {mp}", multipart(step_request(), images(cfg, step_keys[:-1])))
        yield "plan-bad-json", frame(f"plan {mp}", multipart(b'{"ego_states": [', {}))
        yield "plan-truncated", frame(f"plan {mp}", multipart(plan_request(cfg), images(cfg, plan_keys(cfg)))[:900])
    elif kind == "json":
        yield "plan", frame("plan application/json", json_body(plan_request(cfg), images(cfg, plan_keys(cfg))))
        yield "step", frame("step application/json", json_body(step_request(), images(cfg, step_keys)))
        yield "step-charset", frame("step application/json; charset=utf-8",
                                    json_body(step_request(seed=3), images(cfg, step_keys)))
        yield "plan-extra-field", frame("plan application/json",
                                        json_body(plan_request(cfg, extra=1), images(cfg, plan_keys(cfg))))
        yield "plan-bad-base64", frame("plan application/json",
                                       json.dumps({**plan_request(cfg), "images": {"front_0": "!!"}}).encode())
        yield "plan-nested", frame("plan application/json", b'{"ego_states": ' + b"[" * 64 + b"]" * 64 + b"}")
    elif kind == "oip":
        for binary in (False, True):
            for raw in (False, True):
                head, body = oip_body(cfg, raw, binary)
                yield f"{'binary' if binary else 'json'}-{'raw' if raw else 'ego'}", frame(head, body)
        head, body = oip_body(cfg, binary=True, parameters={"binary_data_output": True, "timeout": 500000},
                              outputs=[{"name": "trajectory", "parameters": {"binary_data": False}}])
        yield "binary-params", frame(head, body)
        yield "binary-bad-length", frame("application/octet-stream\t99999999", body)
        yield "json-nested", frame("application/json\t-", b'{"inputs": [{"name": "seed", "datatype": "INT64", '
                                   b'"shape": [1], "data": ' + b"[" * 64 + b"7" + b"]" * 64 + b"}]}")
    else:
        raise ValueError(f"no body seeds of kind {kind!r}")
