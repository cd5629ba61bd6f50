"""Schemathesis strategies for what a JSON Schema cannot say: an image part or a base64 image holds a real
image (the contract's `contentMediaType: image/jpeg`), of the size the served checkpoint takes (the schema's
`x-image`: its minimum size), so the same hooks run against the tiny test checkpoint and the default one.
Loaded by `schemathesis run` (SCHEMATHESIS_HOOKS)."""

import base64
import time

import schemathesis
from hypothesis import strategies as st

from planner_service.client import sample_ego_states, sample_images


def served_image_size(raw_schema: dict) -> tuple[int, int]:
    """The smallest image the served checkpoint takes, from the schema: /v1/plan's first image part's `x-image`."""
    form = raw_schema["paths"]["/v1/plan"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    image = next(v for k, v in form["properties"].items() if k != "request")["x-image"]
    return image["min_width"], image["min_height"]


@schemathesis.hook
def after_load_schema(ctx, schema):
    """JPEGs at twice the served minimum size (a 16:9 frame covers the resize exactly at any scale)."""
    w, h = served_image_size(schema.raw_schema)
    jpegs = list(sample_images(2 * w, 2 * h).values())
    schemathesis.openapi.media_type("image/jpeg", st.sampled_from(jpegs))
    schemathesis.openapi.media_type("image/png", st.sampled_from(jpegs))  # JPEG bytes in a PNG part decode too
    schemathesis.openapi.format("byte", st.sampled_from([base64.b64encode(j).decode() for j in jpegs]))


@schemathesis.hook
def before_call(ctx, case, kwargs):
    """JSON Schema's `integer` includes 7.0; the contract refuses it for `seed` and OIP's `timeout` (JSON integers,
    never coerced), as the README says. Send the integer-valued ones schemathesis draws as integers."""
    body = case.body
    if isinstance(body, dict):
        for part in (body, body.get("request")):
            if isinstance(part, dict) and isinstance(part.get("seed"), float) and part["seed"].is_integer():
                part["seed"] = int(part["seed"])
        params = body.get("parameters")  # the inference request's `timeout` (microseconds) is an integer alike
        if isinstance(params, dict) and isinstance(params.get("timeout"), float) and params["timeout"].is_integer():
            params["timeout"] = int(params["timeout"])
        inputs = body.get("inputs")
        for tensor in inputs if isinstance(inputs, list) else ():  # negative cases may send any JSON there
            if isinstance(tensor, dict) and tensor.get("name") == "seed" and isinstance(tensor.get("data"), list):
                tensor["data"] = [int(v) if isinstance(v, float) and v.is_integer() else v for v in tensor["data"]]


OVERLOAD_CODES = {"deadline", "deadline_unmeetable", "queue_full", "busy", "not_ready", "session_limit"}


@schemathesis.check
def a_503_is_the_contracts(ctx, response, case):
    """A 503 is an overload or deadline answer of the real-time contract, never a crash."""
    if response.status_code == 503:
        error = response.json()["error"]
        if isinstance(error, dict):  # /v1; under /v2 the protocol's body is a message only
            assert error["code"] in OVERLOAD_CODES, error
        else:
            assert isinstance(error, str) and error


@schemathesis.hook("before_call")
def fill_the_request_part(ctx, case, kwargs):
    """schemathesis's coverage phase fills the required parts that have no registered strategy with "" when
    others have one (the images); in a positive case the `request` part gets a valid request instead."""
    body = case.body
    mode = getattr(getattr(case.meta, "generation", None), "mode", None)
    if isinstance(body, dict) and body.get("request") == "" and str(getattr(mode, "value", mode)) == "positive":
        ego = sample_ego_states()
        body["request"] = {"ego_states": ego} if "front_left_0" in body else {"timestamp": time.time(),
                                                                              "ego_state": ego[-1]}
