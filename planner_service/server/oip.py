"""Open Inference Protocol v2 inference (`POST /v2/models/{name}/infer`): tensors <-> the planner's inputs.

Inputs (the model metadata lists them):
- `images` BYTES [history * cameras] (24): the encoded JPEG/PNG frames, camera-major then frame, oldest first:
  front_left_0, front_left_1, front_left_2, front_left_3, front_0, ... rear_left_3 (`image_keys`);
- `ego_states` FP32 [history, 8]: per frame, oldest first, [c1..c4 one-hot command, vx, vy, ax, ay] in the
  rear-axle frame, m/s and m/s^2; or instead the raw fields `command` (BYTES [history] names, or FP32
  [history, 4] one-hot), `velocity` FP32 [history, 2] and `acceleration` FP32 [history, 2];
- `seed` INT64 [1], optional (random when absent, always returned).
Every value goes through the same validation as /v1/plan (schemas.EgoState: finite, physically plausible, one-hot),
so the same input is refused the same way. Request `parameters`: `timeout` (microseconds, Triton's name; the
stricter of it and X-Request-Timeout-Ms wins) and `binary_data_output`. Every field of the request is strict, as
/v1's numbers are: an integer is a JSON integer (not "10", 1e7 or 10.0), a boolean is true or false (not "true" or
1); anything else is a 422 naming the field. `model_name`, which KServe's client puts in the body, must name the
served model when given (routes.py answers another name as it answers one in the path: 404). What a request holds is bounded before
it is built: the JSON's values (`max_json_values`, from the checkpoint's shapes) before it is parsed, the
inputs and outputs by the tensors a request can name, a BYTES tensor's elements by its shape as they are read.

Outputs: `trajectory` FP32 [12, 3] (x, y, heading per pose, metres and radians, 0.5 s apart), `navsim_trajectory`
FP32 [8, 3] (the first 8 poses) and `seed` INT64 [1]; the response's `parameters` carry the timing breakdown in
milliseconds and the checkpoint's identity. `attention` FP32 [num_steps, 2 + cameras * ref_latent_frames], only
when requested (it makes the plan explain): per Euler step the action tokens' attention shares, /v1's `attention`
flattened as [state, front_left frame 0, front_left frame 1, ..., rear_left frame F-1, actions].

Both body forms of the protocol: JSON (`data` flat or nested in row-major order; `images` elements are base64
strings, since images are not UTF-8 text; `command` names are text) and Triton's binary tensor extension (header
`Inference-Header-Content-Length`: the JSON header, then each tensor whose `parameters.binary_data_size` is set,
in input order; a BYTES element is a 4-byte little-endian length and its bytes). Outputs are binary when asked
(`binary_data_output`, or `parameters.binary_data` per requested output), JSON otherwise.
What it does not know: HTTP, deadlines, the worker (routes.py and intake.py hold those).
"""

from __future__ import annotations

import base64
import binascii
import json
import struct
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from planner_service.schemas import MAX_SEED, EgoState, PlanRequest
from planner_service.server.errors import InvalidInput, MalformedRequest, UnsupportedMediaType
from planner_service.server.parsing import check_json_values, header_int

HEADER_LENGTH = "inference-header-content-length"
DATATYPES = {"FP32": np.dtype("<f4"), "INT64": np.dtype("<i8")}  # the numeric datatypes the planner takes
EGO_FIELDS = ("command", "velocity", "acceleration")
INPUTS = ("images", "ego_states", "seed", *EGO_FIELDS)
DEFAULT_OUTPUTS = ("trajectory", "navsim_trajectory", "seed")  # answered when a request names none
OUTPUTS = (*DEFAULT_OUTPUTS, "attention")  # "attention" only when requested: it makes the plan explain
CONTENT_TYPES = ("", "application/json", "application/octet-stream")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)  # no coercion: "10" is not 10, 1 is not true


class InferParameters(_Strict):
    timeout: int | None = Field(None, gt=0, le=2**64 - 1,  # Triton's uint64; the deadline check refuses it after
                                description="deadline from arrival in microseconds (Triton's name)")
    binary_data_output: bool | None = Field(None, description="all outputs in the binary tensor extension")


class TensorParameters(_Strict):
    binary_data_size: int | None = Field(None, ge=0, description="bytes of this tensor in the binary section")


class InferInput(_Strict):
    name: str
    shape: list[int]
    datatype: str
    parameters: TensorParameters | None = None
    data: list[Any] | None = Field(None, description="row-major, flat or nested; BYTES elements base64")


class OutputParameters(_Strict):
    binary_data: bool | None = None


class RequestedOutput(_Strict):
    name: str
    parameters: OutputParameters | None = None


class InferRequest(_Strict):
    model_config = ConfigDict(protected_namespaces=())
    id: str | None = None
    model_name: str | None = Field(None, description="the model the path names, if given (KServe's client sends it)")
    parameters: InferParameters | None = None
    inputs: list[InferInput] = Field(max_length=len(INPUTS))
    outputs: list[RequestedOutput] | None = Field(None, max_length=len(OUTPUTS))


def max_json_values(cfg) -> int:
    """JSON values an inference request may hold: every tensor element as JSON data (images, ego states or their
    raw fields, seed), each tensor's rows and fields, the request's own fields; four times over."""
    elements = cfg.history * (len(cfg.cameras) + cfg.state_dim) + 1
    per_tensor = cfg.history + 16  # nested rows; name, datatype, shape, parameters, binary_data_size, data
    return 4 * (elements + per_tensor * (len(INPUTS) + len(OUTPUTS)) + 16)


def image_keys(cfg) -> list[str]:
    """The `images` tensor's element order: camera-major, then frame (t = 0 oldest)."""
    return [f"{c}_{t}" for c in cfg.cameras for t in range(cfg.history)]


def metadata_inputs(cfg) -> list[dict]:
    return [
        {"name": "images", "datatype": "BYTES", "shape": [cfg.history * len(cfg.cameras)]},
        {"name": "ego_states", "datatype": "FP32", "shape": [cfg.history, cfg.state_dim]},
        {"name": "seed", "datatype": "INT64", "shape": [1]},
    ]


def metadata_outputs(cfg) -> list[dict]:
    return [
        {"name": "trajectory", "datatype": "FP32", "shape": [cfg.action_tokens, 3]},
        {"name": "navsim_trajectory", "datatype": "FP32", "shape": [cfg.navsim_poses, 3]},
        {"name": "seed", "datatype": "INT64", "shape": [1]},
        {"name": "attention", "datatype": "FP32",
         "shape": [cfg.num_steps, 2 + len(cfg.cameras) * cfg.ref_latent_frames]},
    ]


def attention_rows(attention: dict) -> list[list[float]]:
    """/v1's `attention` as the output's rows: per step [state, each camera's frames in order, actions]."""
    return [[s["state"], *(x for shares in s["cameras"].values() for x in shares), s["actions"]]
            for s in attention["steps"]]


class Parsed:
    """An inference request as the planner's inputs: `request` (a PlanRequest: ego states, seed, timeout_ms),
    `images` {key: bytes}, the outputs wanted and which of them go binary, the body's `model_name` if any."""

    def __init__(self, request: PlanRequest, images: dict[str, bytes], outputs: list[str], binary: set[str],
                 request_id: str | None, model_name: str | None = None):
        self.request, self.images, self.outputs, self.binary, self.id = request, images, outputs, binary, request_id
        self.model_name = model_name


def parse_infer(content_type: str, header_length: str | None, body: bytes, cfg) -> Parsed:
    ctype = content_type.split(";")[0].strip().lower()
    if ctype not in CONTENT_TYPES:
        raise UnsupportedMediaType(f"content type {ctype!r}; an inference request is application/json, or the "
                                   "binary tensor extension (with Inference-Header-Content-Length)")
    if header_length is None:
        head, binary = body, b""
    else:
        n = header_int(header_length)
        if n is None or n > len(body):
            raise MalformedRequest(f"Inference-Header-Content-Length {header_length[:32]!r} is not a length within "
                                   f"the {len(body)}-byte body", field="Inference-Header-Content-Length")
        head, binary = body[:n], body[n:]
    check_json_values(head, max_json_values(cfg))
    try:
        req = InferRequest.model_validate_json(head)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"])
        cls = MalformedRequest if first["type"] == "json_invalid" else InvalidInput
        raise cls(f"{field}: {first['msg']}" if field else first["msg"], field=field or None) from None

    tensors, offset = {}, 0
    for i, t in enumerate(req.inputs):
        if t.name in tensors:
            raise InvalidInput(f"input {t.name!r} given twice", field=f"inputs.{i}.name")
        size = t.parameters.binary_data_size if t.parameters else None
        if size is not None:
            if t.data is not None:
                raise InvalidInput(f"input {t.name!r} has both data and binary_data_size", field=f"inputs.{i}")
            if offset + size > len(binary):
                raise MalformedRequest(f"input {t.name!r}: binary_data_size {size} runs past the body's "
                                       f"{len(binary)} binary bytes", field=f"inputs.{i}.parameters")
            tensors[t.name] = (t, binary[offset:offset + size])
            offset += size
        elif t.data is None:
            raise InvalidInput(f"input {t.name!r} has neither data nor binary_data_size", field=f"inputs.{i}")
        else:
            tensors[t.name] = (t, None)
    if offset != len(binary):
        raise MalformedRequest(f"{len(binary) - offset} binary bytes after the last tensor")

    history = cfg.history
    unknown = sorted(tensors.keys() - set(INPUTS))
    if unknown:
        raise InvalidInput(f"unknown input {unknown[0]!r}; inputs are images, ego_states (or command, velocity, "
                           "acceleration) and seed", field="inputs")
    if "images" not in tensors:
        raise InvalidInput("input 'images' is missing", field="inputs")
    keys = image_keys(cfg)
    blobs = _bytes(*tensors["images"], [len(keys)])
    images = dict(zip(keys, blobs))

    raw = [f for f in EGO_FIELDS if f in tensors]
    if "ego_states" in tensors and raw:
        raise InvalidInput("give ego_states or the raw fields (command, velocity, acceleration), not both",
                           field="inputs")
    if "ego_states" in tensors:
        rows = _numbers(*tensors["ego_states"], "FP32", [history, cfg.state_dim])
        states = [{"command": r[:4], "velocity": r[4:6], "acceleration": r[6:8]} for r in rows]
    elif len(raw) == len(EGO_FIELDS):
        t, blob = tensors["command"]
        if t.datatype == "BYTES":
            commands = [b.decode("utf-8", "replace") for b in _bytes(t, blob, [history], b64=False)]
        else:
            commands = _numbers(t, blob, "FP32", [history, 4])
        velocity = _numbers(*tensors["velocity"], "FP32", [history, 2])
        acceleration = _numbers(*tensors["acceleration"], "FP32", [history, 2])
        states = [{"command": c, "velocity": v, "acceleration": a} for c, v, a in zip(commands, velocity, acceleration)]
    else:
        missing = [f for f in EGO_FIELDS if f not in tensors]
        raise InvalidInput("input 'ego_states' is missing" if not raw else f"raw ego-state fields {missing} missing",
                           field="inputs")
    ego = []
    for k, s in enumerate(states):
        try:
            ego.append(EgoState.model_validate(s))
        except ValidationError as exc:
            first = exc.errors()[0]
            field = ".".join(str(p) for p in ("ego_states", k, *first["loc"]))
            raise InvalidInput(f"{field}: {first['msg']}", field=field) from None

    seed = None
    if "seed" in tensors:
        (seed,) = _numbers(*tensors["seed"], "INT64", [1])
        if not 0 <= seed <= MAX_SEED:
            raise InvalidInput(f"seed must be in 0..{MAX_SEED}, got {seed}", field="seed")
    params = req.parameters or InferParameters()
    wanted = req.outputs if req.outputs is not None else [RequestedOutput(name=n) for n in DEFAULT_OUTPUTS]
    names, binary = [], set()
    for i, o in enumerate(wanted):
        if o.name not in OUTPUTS:
            raise InvalidInput(f"output {o.name!r} unknown; outputs are {list(OUTPUTS)}", field=f"outputs.{i}.name")
        names.append(o.name)
        per = o.parameters.binary_data if o.parameters else None
        if per if per is not None else bool(params.binary_data_output):
            binary.add(o.name)
    request = PlanRequest.model_construct(ego_states=ego, seed=seed, explain="attention" in names,
                                          timeout_ms=params.timeout / 1e3 if params.timeout else None)
    return Parsed(request, images, names, binary, req.id, req.model_name)


def _check(t: InferInput, datatype: str, shape: list[int]) -> None:
    if t.datatype != datatype:
        raise InvalidInput(f"input {t.name!r} has datatype {t.datatype}, the planner takes {datatype}",
                           field=t.name)
    if t.shape != shape:
        raise InvalidInput(f"input {t.name!r} has shape {t.shape}, the planner takes {shape}", field=t.name)


def _numbers(t: InferInput, blob: bytes | None, datatype: str, shape: list[int]) -> list:
    """A numeric tensor as nested Python lists (float for FP32, int for INT64), its shape and datatype checked."""
    _check(t, datatype, shape)
    n = int(np.prod(shape))
    if blob is not None:
        dtype = DATATYPES[datatype]
        if len(blob) != n * dtype.itemsize:
            raise MalformedRequest(f"input {t.name!r}: {len(blob)} binary bytes, {datatype} {shape} is "
                                   f"{n * dtype.itemsize}", field=t.name)
        flat = np.frombuffer(blob, dtype).tolist()
    else:
        flat = _flatten(t, shape)
        ok = int if datatype == "INT64" else (int, float)
        if len(flat) != n or any(isinstance(v, bool) or not isinstance(v, ok) for v in flat):
            kind = "integers" if datatype == "INT64" else "numbers"
            raise InvalidInput(f"input {t.name!r}: data must be {n} JSON {kind} ({datatype} {shape})", field=t.name)
        try:
            flat = [float(v) for v in flat] if datatype == "FP32" else flat
        except OverflowError:  # a JSON integer of hundreds of digits
            raise InvalidInput(f"input {t.name!r}: a value is out of the FP32 range", field=t.name) from None
        if datatype == "FP32":
            flat = np.asarray(flat, np.float32).tolist()  # the tensor's precision, as the binary form gives it
    return np.asarray(flat, dtype=object).reshape(shape).tolist() if len(shape) > 1 else flat


def _bytes(t: InferInput, blob: bytes | None, shape: list[int], b64: bool = True) -> list[bytes]:
    """A BYTES tensor's elements; in JSON they are base64 strings (`b64`), or UTF-8 text (command names)."""
    _check(t, "BYTES", shape)
    n = int(np.prod(shape))
    if blob is not None:
        out, pos = [], 0
        while pos < len(blob):
            if len(out) == n:  # counted as read: 4 zero bytes are an element, a 32 MB tensor 8 million of them
                raise InvalidInput(f"input {t.name!r} holds more than {n} elements, shape {shape}", field=t.name)
            if pos + 4 > len(blob):
                raise MalformedRequest(f"input {t.name!r}: a truncated element length", field=t.name)
            (size,) = struct.unpack_from("<I", blob, pos)
            if pos + 4 + size > len(blob):
                raise MalformedRequest(f"input {t.name!r}: element {len(out)} runs past the tensor", field=t.name)
            out.append(blob[pos + 4:pos + 4 + size])
            pos += 4 + size
    else:
        flat = _flatten(t, shape)
        if any(not isinstance(v, str) for v in flat):
            raise InvalidInput(f"input {t.name!r}: BYTES elements in JSON are strings", field=t.name)
        out = [] if b64 else [v.encode() for v in flat]
        for k, v in enumerate(flat if b64 else ()):
            try:
                out.append(base64.b64decode(v, validate=True))
            except (binascii.Error, ValueError):
                raise MalformedRequest(f"input {t.name!r}: element {k} is not base64", field=t.name) from None
    if len(out) != n:
        raise InvalidInput(f"input {t.name!r} holds {len(out)} elements, shape {shape} needs {n}", field=t.name)
    return out


def _flatten(t: InferInput, shape: list[int]) -> list:
    """`data` in row-major order: flat, or nested exactly as `shape` (every row its length)."""
    def flat(data, shape):
        if not any(isinstance(v, list) for v in data):
            return list(data)
        if not shape or len(data) != shape[0] or not all(isinstance(v, list) for v in data):
            raise ValueError
        rows = [flat(v, shape[1:]) for v in data]
        if any(len(r) != int(np.prod(shape[1:])) for r in rows):
            raise ValueError
        return [x for r in rows for x in r]

    try:
        return flat(t.data, shape)
    except ValueError:
        raise InvalidInput(f"input {t.name!r}: nested data is not shaped {shape}", field=t.name) from None


def infer_response(parsed: Parsed, plan, model: dict, timing_ms: dict) -> tuple[bytes, dict[str, str]]:
    """The response body and its headers (Inference-Header-Content-Length when any output is binary)."""
    values = {"trajectory": np.asarray(plan.poses, "<f4"), "navsim_trajectory": np.asarray(plan.navsim, "<f4"),
              "seed": np.asarray([plan.seed], "<i8")}
    if plan.attention is not None:
        values["attention"] = np.asarray(attention_rows(plan.attention), "<f4")  # (steps, groups)
    datatypes = {"trajectory": "FP32", "navsim_trajectory": "FP32", "seed": "INT64", "attention": "FP32"}
    outputs, blobs = [], []
    for name in parsed.outputs:
        v = values[name]
        out = {"name": name, "datatype": datatypes[name], "shape": list(v.shape)}
        if name in parsed.binary:
            blob = v.tobytes()
            out["parameters"] = {"binary_data_size": len(blob)}
            blobs.append(blob)
        else:
            out["data"] = v.reshape(-1).tolist()
        outputs.append(out)
    head = {"model_name": model["name"], "model_version": model["version"],
            **({"id": parsed.id} if parsed.id is not None else {}),
            "parameters": {**{f"{k}_ms": float(v) for k, v in timing_ms.items()}, "sha256": model["sha256"],
                           "trained": model["trained"]},
            "outputs": outputs}
    body = json.dumps(head).encode()
    if not blobs:
        return body, {"content-type": "application/json"}
    return body + b"".join(blobs), {"content-type": "application/octet-stream", HEADER_LENGTH: str(len(body))}
