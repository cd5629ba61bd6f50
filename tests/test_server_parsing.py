"""Request bodies and schemas: multipart and base64 JSON carry the same request; bad input names its field."""

import base64
import json

import httpx
import pytest

from planner_service import schemas
from planner_service.server.errors import InvalidInput, MalformedRequest, UnsupportedMediaType
from planner_service.server.parsing import split_body

EGO = {"command": "straight", "velocity": [8.0, 0.0], "acceleration": [0.0, 0.0]}
IMAGES = {"front_0": b"\xff\xd8abc", "rear_3": bytes(range(256)) * 10}


def multipart(request: dict | bytes, images=IMAGES):
    raw = request if isinstance(request, bytes) else json.dumps(request).encode()
    files = [("request", ("r.json", raw, "application/json"))]
    files += [(k, (f"{k}.jpg", v, "image/jpeg")) for k, v in images.items()]
    r = httpx.Request("POST", "http://x", files=files)
    return r.headers["content-type"], r.read()


def split(ctype, body):
    return split_body(ctype, body, schemas.PlanRequest, schemas.PlanRequestJSON)


def test_multipart_and_base64_json_give_the_same_request_and_bytes():
    req = {"ego_states": [EGO] * 4, "seed": 3}
    a, imgs_a = split(*multipart(req))
    body = json.dumps({**req, "images": {k: base64.b64encode(v).decode() for k, v in IMAGES.items()}}).encode()
    b, imgs_b = split("application/json", body)
    assert imgs_a == imgs_b == IMAGES
    assert a.model_dump() == b.model_dump(exclude={"images"})
    assert a.ego_states[0].vector() == [0.0, 1.0, 0.0, 0.0, 8.0, 0.0, 0.0, 0.0]


def test_truncated_multipart_is_malformed():
    ctype, body = multipart({"ego_states": [EGO] * 4})
    with pytest.raises(MalformedRequest, match="truncated"):
        split(ctype, body[:-40])


def test_duplicate_part_and_missing_request_part_are_refused():
    ctype, body = multipart({"ego_states": [EGO]})
    dup = body.replace(b'name="rear_3"', b'name="front_0"')
    with pytest.raises(InvalidInput, match="more than once"):
        split(ctype, dup)
    no_req = body.replace(b'name="request"', b'name="front_1"')
    with pytest.raises(InvalidInput) as e:
        split(ctype, no_req)
    assert e.value.detail["field"] == "request"


def test_invalid_json_is_malformed_and_invalid_fields_are_named():
    with pytest.raises(MalformedRequest):
        split(*multipart(b"{not json"))
    with pytest.raises(InvalidInput) as e:
        split(*multipart({"ego_states": [EGO], "colour": "red"}))
    assert e.value.detail["field"] == "request.colour"


def test_every_problem_is_named_at_once():
    with pytest.raises(InvalidInput) as e:
        split("application/json", json.dumps({"bogus": 1, "images": {}}).encode())
    message = str(e.value.message)
    assert "ego_states" in message and "bogus" in message


def test_bad_base64_names_the_image():
    body = json.dumps({"ego_states": [EGO] * 4, "images": {"front_2": "***"}}).encode()
    with pytest.raises(MalformedRequest) as e:
        split("application/json", body)
    assert e.value.detail["field"] == "images.front_2"


def test_other_content_types_are_unsupported():
    with pytest.raises(UnsupportedMediaType):
        split("text/plain", b"hello")


@pytest.mark.parametrize("bad, loc", [
    ({"velocity": [float("nan"), 0]}, ("velocity", 0)),
    ({"velocity": [0, float("inf")]}, ("velocity", 1)),
    ({"velocity": [70.5, 0]}, ("velocity", 0)),
    ({"acceleration": [0, -20.5]}, ("acceleration", 1)),
    ({"velocity": [1, 2, 3]}, ("velocity",)),
    ({"command": [1, 1, 0, 0]}, ("command",)),
    ({"command": "reverse"}, ("command",)),
    ({"yaw_rate": 0.1}, ("yaw_rate",)),
])
def test_implausible_or_unknown_ego_state_is_refused_never_clipped(bad, loc):
    with pytest.raises(Exception) as e:
        schemas.EgoState.model_validate({**EGO, **bad})
    assert e.value.errors()[0]["loc"][:len(loc)] == loc


def test_physical_limits_are_accepted_and_kept_exactly():
    s = schemas.EgoState(command=[0, 0, 0, 1], velocity=[70, -70], acceleration=[20, -20])
    assert s.vector() == [0, 0, 0, 1, 70, -70, 20, -20]
