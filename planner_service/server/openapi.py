"""The OpenAPI document as the service's contract: what a schema-valid request is, what each route answers.

FastAPI's generated document (paths, response models, the errors each route declares) is completed with what
FastAPI cannot see, because the routes read their bodies themselves:
- the plan bodies: multipart with the JSON part `request` and one binary part per image, each by name
  (`front_left_0` ... `rear_left_3`; the six camera names for streaming), or JSON with the same images as
  base64 properties; `ego_states` with its length (the checkpoint's history);
- the Open Inference Protocol inference body: the inputs the model metadata lists, in that order (JSON form;
  the binary tensor extension is described in prose), at the model's path and at its version's;
- what an image must be, from the served checkpoint and the settings (`image_constraints`): JPEG or PNG
  (`contentMediaType`, each part's `encoding`), at least the checkpoint's resize size, at most MAX_PIXELS, not
  empty, within the byte limits; in each image's description and, for tools, its `x-image` object;
- the headers: `X-Request-ID` (request and response), `X-Request-Timeout-Ms` (plan routes) and `Retry-After`
  (503 answers);
- the bearer security scheme, required on every route but the health probes when the server has a token.
What it does not know: how requests are served (routes.py); the schemas of the models (schemas.py).
"""

from __future__ import annotations

from fastapi.openapi.utils import get_openapi

from planner_service import schemas
from planner_service.config import CAMERAS
from planner_service.image_headers import MAX_PIXELS
from planner_service.server import oip

REQUEST_ID = {"name": "X-Request-ID", "in": "header", "required": False,
              "description": "the request's id, echoed in the response and its `request_id` (default: a UUID)",
              "schema": {"type": "string", "pattern": r"^[\x21-\x7e]{1,128}$"}}
REQUEST_ID_HEADER = {"description": "the request's id", "schema": {"type": "string"}}
RETRY_AFTER = {"description": "seconds to wait before retrying (overload, admission, not ready)",
               "schema": {"type": "string", "pattern": "^[0-9]+$"}}
PROBES = ("/v2/health/live", "/v2/health/ready")
INFER_ROUTES = ("/v2/models/{name}/infer", "/v2/models/{name}/versions/{version}/infer")
PLAN_ROUTES = ("/v1/plan", "/v1/vehicles/{vehicle_id}/plan", "/v1/imagine", *INFER_ROUTES)
_VALIDATION_SCHEMAS = ("HTTPValidationError", "ValidationError")


def build(app, runtime) -> dict:
    settings, cfg = runtime.settings, runtime.planner.cfg if runtime.planner is not None else None
    cameras = list(cfg.cameras) if cfg is not None else list(CAMERAS)
    history = cfg.history if cfg is not None else 4
    image = image_constraints(cfg, settings)
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    comps = doc.setdefault("components", {})
    models = comps.setdefault("schemas", {})
    for name in _VALIDATION_SCHEMAS:
        models.pop(name, None)
    for model in (schemas.PlanRequest, schemas.VehicleFrame):
        js = model.model_json_schema(ref_template="#/components/schemas/{model}")
        models.update(js.pop("$defs", {}))
        models[model.__name__] = js
    models["PlanRequest"]["properties"]["ego_states"].update(minItems=history, maxItems=history)
    timeout = models["PlanRequest"]["properties"]["timeout_ms"]["anyOf"][0]
    timeout["maximum"] = settings.max_timeout_ms
    models["VehicleFrame"]["properties"]["timeout_ms"]["anyOf"][0]["maximum"] = settings.max_timeout_ms
    history_keys = [f"{c}_{t}" for c in cameras for t in range(history)]
    models["PlanRequestJSON"] = _json_body(models["PlanRequest"], history_keys, "POST /v1/plan as application/json",
                                           image)
    models["VehicleFrameJSON"] = _json_body(models["VehicleFrame"], cameras, "streaming as application/json", image)
    models["InferRequest"] = _infer_request(history_keys, history, settings.max_timeout_ms, image)
    comps["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer",
                                           "description": "`Authorization: Bearer <token>` (RFC 6750)"}}

    secured = settings.api_token is not None
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            if path in PROBES:
                op["security"] = []
                continue
            op["security"] = [{"bearer": []}] if secured else []
            params = op.setdefault("parameters", [])
            for param in params:
                if param["name"] == "version" and runtime.model_info is not None:  # the one version served
                    param["schema"] = {"type": "string", "enum": [runtime.model_info["version"]]}
            params.append(REQUEST_ID)
            if path in PLAN_ROUTES:
                params.append({"name": "X-Request-Timeout-Ms", "in": "header", "required": False,
                               "description": "the request's deadline in ms from arrival (the stricter of it and "
                                              "the body's wins); with it, an unmeetable request is refused before "
                                              "its body is uploaded",
                               "schema": {"type": "number", "exclusiveMinimum": 0,
                                          "maximum": settings.max_timeout_ms}})
            _validation_answer(path, op)
            error = _ref("OIPError" if path.startswith("/v2") else "ErrorResponse")
            for status, why in (("400", "a malformed X-Request-ID"), ("401", "bearer token missing or wrong")):
                answer = op["responses"].setdefault(status, {"description": why})
                answer["content"] = {"application/json": {"schema": error}}  # also under text/plain routes
            for status, answer in op.get("responses", {}).items():
                headers = answer.setdefault("headers", {})
                headers["X-Request-ID"] = REQUEST_ID_HEADER
                if status == "503":
                    headers["Retry-After"] = RETRY_AFTER
            if not secured:
                op.get("responses", {}).pop("401", None)
    for path in ("/v1/plan", "/v1/imagine"):  # the same inputs
        doc["paths"][path]["post"]["requestBody"] = _plan_body(models["PlanRequest"], "PlanRequestJSON", history_keys,
                                                               image)
    doc["paths"]["/v1/vehicles/{vehicle_id}/plan"]["post"]["requestBody"] = _plan_body(
        models["VehicleFrame"], "VehicleFrameJSON", cameras, image)
    for path in INFER_ROUTES:
        infer = doc["paths"][path]["post"]
        infer["requestBody"] = {"required": True, "description": _body_limits(settings.max_body_bytes),
                                "content": {"application/json": {"schema": _ref("InferRequest")}}}
        infer["responses"]["200"]["content"]["application/octet-stream"] = {
            "schema": {"type": "string", "format": "binary",
                       "description": "the binary tensor extension: the JSON header (Inference-Header-Content-Length "
                                      "bytes), then each binary output"}}
    doc["paths"]["/v2/repository/index"]["post"]["requestBody"] = {"required": False, "content": {
        "application/json": {"schema": {"type": "object", "additionalProperties": False, "properties": {
            "ready": {"type": "boolean", "description": "list only the models ready to serve"},
            "repository_name": {"type": "string"}}}}}}
    return doc


def image_constraints(cfg, settings) -> dict:
    """What the server takes as a camera image (preprocess.py and image_headers.py hold it to this): `x-image`
    for tools, and the sentence each image's description says."""
    min_w, min_h = (cfg.resize_width, cfg.resize_height) if cfg is not None else (None, None)
    facts = {"formats": ["image/jpeg", "image/png"], "min_width": min_w, "min_height": min_h,
             "max_pixels": MAX_PIXELS, "max_decoded_bytes": settings.max_image_decoded_bytes,
             "max_request_decoded_bytes": settings.max_request_decoded_bytes,
             "max_body_bytes": settings.max_body_bytes}
    size = f"at least {min_w}x{min_h} pixels (the served checkpoint's resize size; a smaller one is refused with " \
           "422 `image_too_small`, never upscaled)" if cfg is not None else "at least the checkpoint's resize size"
    text = (f"a camera frame: JPEG (8-bit Huffman, baseline or progressive, 1 or 3 components) or PNG (not "
            f"animated), by its bytes, not its name (anything else is 400 `unsupported_format`, 0 bytes 400 "
            f"`empty_image`); {size}; at most {MAX_PIXELS} pixels and {settings.max_image_decoded_bytes} bytes "
            f"of decode memory (422 `image_too_large`); a request's images at most "
            f"{settings.max_request_decoded_bytes} decoded bytes, its body at most {settings.max_body_bytes} bytes")
    return {"x-image": facts, "description": text}


def _body_limits(max_body_bytes: int) -> str:
    return f"at most {max_body_bytes} bytes (413 beyond); the images as each image part says"


def _validation_answer(path: str, op: dict) -> None:
    """FastAPI's generated 422 (its own validation error body): under /v1 our ErrorResponse; under /v2 the only
    parameter is a model name, which no value fails, so there is none."""
    answer = op.get("responses", {}).get("422")
    if answer is None or "HTTPValidationError" not in str(answer):
        return
    if path.startswith("/v2"):
        del op["responses"]["422"]
    else:
        answer["content"] = {"application/json": {"schema": _ref("ErrorResponse")}}


def _ref(name: str) -> dict:
    return {"$ref": f"#/components/schemas/{name}"}


def _plan_body(request: dict, json_model: str, keys: list[str], image: dict) -> dict:
    """Multipart: the `request` part's schema inline (generators fill an inline part, not always a $ref one)."""
    images = {k: {"type": "string", "format": "binary", "contentMediaType": "image/jpeg", "minLength": 1, **image}
              for k in keys}
    encoding = {k: {"contentType": "image/jpeg, image/png"} for k in keys}
    encoding["request"] = {"contentType": "application/json"}
    return {"required": True, "description": _body_limits(image["x-image"]["max_body_bytes"]), "content": {
        "multipart/form-data": {
            "schema": {"type": "object", "required": ["request", *keys], "additionalProperties": False,
                       "properties": {"request": request, **images},
                       "description": "the JSON part `request`, then one JPEG or PNG part per image, by name"},
            "encoding": encoding},
        "application/json": {"schema": _ref(json_model)},
    }}


def _json_body(request: dict, keys: list[str], title: str, constraints: dict) -> dict:
    """The multipart `request` part's schema plus `images`: {key: base64 image} for exactly `keys`."""
    image = _base64_image(constraints)
    return {**request, "title": title, "required": [*request.get("required", []), "images"],
            "properties": {**request["properties"],
                           "images": {"type": "object", "required": keys, "additionalProperties": False,
                                      "properties": {k: image for k in keys}}}}


def _base64_image(constraints: dict) -> dict:
    return {"type": "string", "format": "byte", "contentEncoding": "base64", "contentMediaType": "image/jpeg",
            "minLength": 4, "x-image": constraints["x-image"],
            "description": "base64 of " + constraints["description"]}


def _infer_request(keys: list[str], history: int, max_timeout_ms: float, image: dict) -> dict:
    speed = {"type": "number", "minimum": -schemas.MAX_SPEED, "maximum": schemas.MAX_SPEED}
    accel = {"type": "number", "minimum": -schemas.MAX_ACCEL, "maximum": schemas.MAX_ACCEL}
    rows = [{"type": "array", "minItems": 8, "maxItems": 8, "items": False,
             "prefixItems": [*({"const": float(i == k)} for i in range(4)), speed, speed, accel, accel]}
            for k in range(4)]

    def tensor(name: str, datatype: str, shape: list[int], data: dict, description: str) -> dict:
        return {"type": "object", "required": ["name", "datatype", "shape", "data"], "additionalProperties": False,
                "description": description,
                "properties": {"name": {"const": name}, "datatype": {"const": datatype},
                               "shape": {"const": shape}, "data": data}}

    images = tensor("images", "BYTES", [len(keys)], {
        "type": "array", "minItems": len(keys), "maxItems": len(keys),
        "items": _base64_image(image)},
        f"base64 JPEG/PNG frames, camera-major then frame (oldest first): {', '.join(keys[:2])} ... {keys[-1]}")
    ego = tensor("ego_states", "FP32", [history, 8], {
        "type": "array", "minItems": history, "maxItems": history, "items": {"oneOf": rows}},
        "per frame, oldest first: [c1..c4 one-hot command, vx, vy, ax, ay] (m/s, m/s^2); nested or flat")
    seed = tensor("seed", "INT64", [1], {
        "type": "array", "minItems": 1, "maxItems": 1,
        "items": {"type": "integer", "minimum": 0, "maximum": schemas.MAX_SEED}}, "optional; returned")
    outputs = {"type": "array", "maxItems": len(oip.OUTPUTS), "items": {  # at most one request per output
        "type": "object", "required": ["name"], "additionalProperties": False,
        "properties": {"name": {"enum": list(oip.OUTPUTS)},
                       "parameters": {"type": "object", "additionalProperties": False,
                                      "properties": {"binary_data": {"type": "boolean"}}}}}}
    return {
        "title": "InferRequest", "type": "object", "required": ["inputs"], "additionalProperties": False,
        "description": "Open Inference Protocol inference request (JSON form). The binary tensor extension "
                       "(Inference-Header-Content-Length) and the raw ego-state fields (command, velocity, "
                       "acceleration instead of ego_states) are accepted too.",
        "properties": {
            "id": {"type": "string"},
            "parameters": {"type": "object", "additionalProperties": False, "properties": {
                "timeout": {"type": "integer", "minimum": 1, "maximum": int(max_timeout_ms * 1000),
                            "description": "deadline in microseconds from arrival"},
                "binary_data_output": {"type": "boolean"}}},
            "inputs": {"type": "array", "minItems": 2, "maxItems": 3, "items": False,
                       "prefixItems": [images, ego, seed]},
            "outputs": outputs,
        },
    }
