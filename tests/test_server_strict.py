"""A hostile client's view of the service: every count it controls is bounded before the server allocates for it
(metric series, JSON values, tensors, binary elements), every number it sends is ASCII decimal, and credentials
are unambiguous; each refusal is the service's JSON error, never a 500."""

import asyncio
import base64
import json
import random
import socket
import string
import tracemalloc

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families
from pydantic import SecretStr, ValidationError

from planner_service import schemas
from planner_service.cli import main
from planner_service.client import sample_ego_states, sample_images
from planner_service.config import CAMERAS
from planner_service.server import oip
from planner_service.server.errors import InvalidInput, PayloadTooLarge
from planner_service.server.metrics import METHODS, UNMATCHED
from planner_service.server.parsing import check_json_values
from planner_service.server.settings import Settings

EGO = sample_ego_states()
STATE = {"command": "straight", "velocity": [1.0, 0.0], "acceleration": [0.0, 0.0]}


@pytest.fixture(scope="module")
def images():
    return sample_images(130, 74)


def infer_url(served) -> str:
    return f"{served.url}/v2/models/{served.rt.model_info['name']}/infer"


def never_parsed(monkeypatch, model):
    """Fail the test if `model` ever parses JSON: the refusal must come before the whole body becomes a tree."""
    def spy(cls, *a, **kw):
        raise AssertionError(f"{model.__name__}.model_validate_json was called")

    monkeypatch.setattr(model, "model_validate_json", classmethod(spy))


# -- metric labels -------------------------------------------------------------------------------------------

def request_series(served) -> set:
    text = httpx.get(served.url + "/metrics").text
    return {(s.name, tuple(sorted(s.labels.items()))) for f in text_string_to_metric_families(text)
            if f.name in ("planner_requests", "planner_request_duration_seconds") for s in f.samples}


def test_made_up_methods_and_paths_add_a_fixed_handful_of_series(served):
    rng = random.Random(0)
    word = lambda n: "".join(rng.choice(string.ascii_letters) for _ in range(n))  # noqa: E731
    request_series(served)
    before = request_series(served)  # the scrape's own series included
    with httpx.Client(base_url=served.url) as c:
        for k in range(100):
            path = f"/{word(8)}/{word(5)}" if k % 2 else "/v1/model"  # unmatched, or a route's 405
            assert c.request(word(rng.randint(3, 12)).upper(), path).status_code in (404, 405)
    added = request_series(served) - before
    # (unmatched, other, 404) and (/v1/model, other, 405): one counter and 22 histogram samples each
    assert len(added) <= 2 * 23, len(added)
    assert {dict(labels)["handler"] for _, labels in added} == {UNMATCHED, "/v1/model"}
    assert {dict(labels)["method"] for _, labels in request_series(served)} <= METHODS | {"other"}


# -- JSON value counts, before the JSON is parsed ------------------------------------------------------------

def test_400k_ego_states_are_refused_before_pydantic_parses_them(served, monkeypatch):
    never_parsed(monkeypatch, schemas.PlanRequestJSON)
    never_parsed(monkeypatch, schemas.PlanRequest)
    body = json.dumps({"ego_states": [STATE] * 400_000, "images": {}}).encode()  # 31 MB
    r = httpx.post(served.url + "/v1/plan", content=body, headers={"content-type": "application/json"}, timeout=60)
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large", r.text
    assert "JSON values" in r.json()["error"]["message"]
    files = [("request", ("r.json", body[:-len(b', "images": {}}')] + b"}", "application/json"))]
    r = httpx.post(served.url + "/v1/plan", files=files, timeout=60)
    assert r.status_code == 413 and r.json()["error"]["field"] == "request", r.text


def test_ego_states_must_hold_the_checkpoints_history(served, images):
    body = {"ego_states": EGO + EGO[:1], "images": {k: base64.b64encode(v).decode() for k, v in images.items()}}
    r = httpx.post(served.url + "/v1/plan", json=body, timeout=30)
    assert r.status_code == 422 and r.json()["error"]["field"] == "ego_states", r.text
    assert "must hold 4 states" in r.json()["error"]["message"]


def test_200k_oip_inputs_are_refused_before_pydantic_parses_them(served, monkeypatch):
    never_parsed(monkeypatch, oip.InferRequest)
    extra = [{"name": "x", "shape": [1], "datatype": "FP32", "data": [0]}] * 200_000
    body = json.dumps({"inputs": [{"name": "images", "shape": [24], "datatype": "BYTES", "data": ["AA=="] * 24},
                                  *extra]}).encode()
    r = httpx.post(infer_url(served), content=body, headers={"content-type": "application/json"}, timeout=60)
    assert r.status_code == 413 and "JSON values" in r.json()["error"], r.text


def test_oip_inputs_and_outputs_are_capped_at_the_tensors_a_request_can_name(served):
    names = [*oip.INPUTS, "x"]
    body = {"inputs": [{"name": n, "shape": [1], "datatype": "FP32", "data": [0]} for n in names]}
    r = httpx.post(infer_url(served), json=body)
    assert r.status_code == 422 and "inputs" in r.json()["error"], r.text
    body = {"inputs": [], "outputs": [{"name": "seed"}] * (len(oip.OUTPUTS) + 1)}
    r = httpx.post(infer_url(served), json=body)
    assert r.status_code == 422 and "outputs" in r.json()["error"], r.text


def test_a_valid_json_inference_request_is_well_under_the_value_cap(served, images):
    cfg = served.rt.planner.cfg
    ego = [[*([0.0, 1.0, 0.0, 0.0]), 1.0, 0.0, 0.0, 0.0]] * cfg.history  # nested rows, the densest valid form
    body = {"id": "trip-1", "parameters": {"binary_data_output": False},
            "inputs": [{"name": "images", "shape": [24], "datatype": "BYTES", "parameters": {},
                        "data": [base64.b64encode(images[k]).decode() for k in oip.image_keys(cfg)]},
                       {"name": "ego_states", "shape": [cfg.history, 8], "datatype": "FP32", "data": ego},
                       {"name": "seed", "shape": [1], "datatype": "INT64", "data": [3]}],
            "outputs": [{"name": n, "parameters": {"binary_data": False}} for n in oip.OUTPUTS]}
    raw = json.dumps(body).encode()
    assert 3 * (raw.count(b",") + raw.count(b"[") + raw.count(b"{") + 1) < oip.max_json_values(cfg)
    r = httpx.post(infer_url(served), content=raw, timeout=30)
    assert r.status_code == 200, r.text


def test_binary_bytes_elements_beyond_the_shape_are_refused_as_they_are_counted(served):
    cfg = served.rt.planner.cfg
    blob = bytes(4 * 1_000_000)  # a million empty elements where the shape says 24
    head = json.dumps({"inputs": [{"name": "images", "shape": [24], "datatype": "BYTES",
                                   "parameters": {"binary_data_size": len(blob)}}]}).encode()
    body = head + blob
    tracemalloc.start()
    try:
        with pytest.raises(InvalidInput, match="more than 24 elements"):
            oip.parse_infer("application/octet-stream", str(len(head)), body, cfg)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 3 * len(blob), peak  # the body's slices, never an object per element


def test_oip_numbers_too_large_for_their_type_are_422_not_500(served):
    cfg = served.rt.planner.cfg
    big = "9" * 400
    head = json.dumps({"inputs": [], "parameters": {"timeout": 1}}).replace('"timeout": 1', f'"timeout": {big}')
    with pytest.raises(InvalidInput, match="timeout"):
        oip.parse_infer("application/json", None, head.encode(), cfg)
    ego = '{"name": "ego_states", "shape": [4, 8], "datatype": "FP32", "data": [%s]}' % ", ".join([big] * 32)
    images = '{"name": "images", "shape": [24], "datatype": "BYTES", "data": [%s]}' % ", ".join(['"AA=="'] * 24)
    r = httpx.post(infer_url(served), content=f'{{"inputs": [{images}, {ego}]}}')
    assert r.status_code == 422 and "ego_states" in r.json()["error"], r.text


def test_the_json_value_bound_needs_no_parse():
    check_json_values(b'{"a": [1, 2, {"b": 3}]}', 6)  # 6 values: the object, 1, 2, {...}, 3, the list
    with pytest.raises(PayloadTooLarge, match="JSON values"):
        check_json_values(b'{"a": [1, 2, {"b": 3}]}', 5)


# -- header numbers: ASCII digits only -----------------------------------------------------------------------

@pytest.mark.parametrize("value", [b"\xb2", b"1" * 5000, b"+5", b"0x10"])
def test_a_malformed_inference_header_length_is_400(served, value):
    r = httpx.post(infer_url(served), content=b"{}", headers={"Inference-Header-Content-Length": value})
    assert r.status_code == 400 and "Inference-Header-Content-Length" in r.json()["error"], r.text


@pytest.mark.parametrize("value", ["1_000", "\xa0100", "0x10", "1e400"])
def test_a_request_timeout_that_is_not_ascii_decimal_is_400(served, value):
    r = httpx.post(served.url + "/v1/plan", json={}, headers={"X-Request-Timeout-Ms": value.encode("latin-1")})
    assert r.status_code == 400 and r.json()["error"]["field"] == "X-Request-Timeout-Ms", r.text


def asgi(app, method: str, path: str, headers: list, body: bytes = b"") -> tuple[int, dict]:
    """One request straight into the ASGI app: what a server that let any header through would hand it."""
    sent = []

    async def receive():
        return {"type": "http.request", "body": body, "more_body": False}

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method, "scheme": "http",
             "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "headers": headers, "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80)}
    asyncio.run(app(scope, receive, send))
    status = next(m["status"] for m in sent if m["type"] == "http.response.start")
    return status, json.loads(b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body"))


def test_a_content_length_of_non_ascii_digits_is_400(served):
    headers = [(b"content-type", b"application/json"), (b"content-length", b"\xb2")]
    status, body = asgi(served.app, "POST", "/v1/plan", headers, b"{}")
    assert status == 400 and body["error"]["code"] == "malformed_request", body
    assert body["error"]["field"] == "Content-Length"
    # over HTTP the protocol refuses it first, with the service's JSON 400
    with socket.create_connection(("127.0.0.1", served.port)) as s:
        s.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Length: \xb2\r\n\r\n{}")
        assert s.recv(4096).startswith(b"HTTP/1.1 400 ")


def test_an_image_key_with_a_non_ascii_frame_digit_is_422(served, images):
    body = {"ego_states": EGO, "images": {**{k: base64.b64encode(v).decode() for k, v in images.items()},
                                          f"{CAMERAS[0]}_\u00b2": "AA=="}}
    r = httpx.post(served.url + "/v1/plan", json=body, timeout=30)
    assert r.status_code == 422 and r.json()["error"]["code"] == "unknown_image", r.text


@pytest.mark.parametrize("length", [71, 300])
def test_a_multipart_boundary_longer_than_rfc_2046_allows_is_400_not_500(served, length):
    """Found by the fuzz campaign: python-multipart refuses boundaries over 256 bytes in its constructor, which
    ran outside the parse's error mapping (a 500)."""
    boundary = "b" * length
    body = f"--{boundary}\r\nContent-Disposition: form-data; name=\"request\"\r\n\r\n{{}}\r\n--{boundary}--\r\n"
    r = httpx.post(served.url + "/v1/plan", content=body.encode(), timeout=30,
                   headers={"content-type": f"multipart/form-data; boundary={boundary}"})
    assert r.status_code == 400 and r.json()["error"]["code"] == "malformed_request", r.text
    assert "RFC 2046" in r.json()["error"]["message"]


# -- authorization -------------------------------------------------------------------------------------------

def test_two_authorization_headers_are_malformed_whichever_comes_first(served):
    settings = served.rt.settings
    try:
        settings.api_token = SecretStr("s3cret-token")
        right, wrong = ("Authorization", "Bearer s3cret-token"), ("Authorization", "Bearer wrong")
        assert httpx.get(served.url + "/v1/model", headers=[right]).status_code == 200
        for headers in ([right, wrong], [wrong, right], [right, right]):
            r = httpx.get(served.url + "/v1/model", headers=headers)
            assert r.status_code == 400 and r.json()["error"]["code"] == "malformed_request", (headers, r.text)
            assert r.json()["error"]["field"] == "Authorization"
    finally:
        settings.api_token = None


@pytest.mark.parametrize("token", ["", "two words", "tab\there", "trailing ", "a=b", "caf\u00e9", "x\n"])
def test_a_token_the_bearer_syntax_cannot_carry_is_a_start_up_error(token):
    with pytest.raises(ValidationError, match="api_token") as err:
        Settings(api_token=token)
    if token.strip():
        assert token not in str(err.value)  # never echoed: it may be a near-miss of the real secret


def test_tokens_of_every_b64token_character_are_accepted():
    for token in ("s3cret", "A-Z.a_z~0+9/", "abc==", "x"):
        assert Settings(api_token=token).api_token.get_secret_value() == token


def test_serve_with_an_invalid_token_exits_1_with_a_readable_message(monkeypatch, capsys):
    monkeypatch.setenv("PLANNER_API_TOKEN", "two words")
    assert main(["serve"]) == 1
    err = capsys.readouterr().err
    assert "api_token" in err and "Traceback" not in err and "two words" not in err, err
