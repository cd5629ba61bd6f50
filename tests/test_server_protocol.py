"""The real-time server's strict input and its Open Inference Protocol answers: JSON numbers, bearer credentials
by RFC 6750, v2 metadata and error bodies, tritonclient's calls, and every answer on time under load."""

import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from pydantic import SecretStr

from test_server import EGO, multipart
from test_server_realtime import images, post, rt, srv  # noqa: F401 - images, rt, srv: fixtures
from planner_service import __version__
from planner_service.server.deps import deadline, require_token
from planner_service.server.errors import Unauthorized
from planner_service.server.settings import Settings


# -- 5. strict input -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("edit, field", [
    (lambda r: {**r, "seed": "7"}, "request.seed"),
    (lambda r: {**r, "seed": 7.0}, "request.seed"),
    (lambda r: {**r, "seed": True}, "request.seed"),
    (lambda r: {**r, "timeout_ms": "800"}, "request.timeout_ms"),
    (lambda r: {**r, "ego_states": [{**EGO[0], "velocity": ["8.0", 0.0]}] + EGO[1:]},
     "request.ego_states.0.velocity.0"),
    (lambda r: {**r, "ego_states": [{**EGO[0], "acceleration": [True, 0.0]}] + EGO[1:]},
     "request.ego_states.0.acceleration.0"),
])
def test_numbers_must_be_json_numbers_and_integers_integers(srv, rt, images, edit, field):
    r = post(srv, "/v1/plan", files=multipart(edit({"ego_states": EGO}), images))
    assert r.status_code == 422 and r.json()["error"]["field"] == field, r.text
    assert "valid" in r.json()["error"]["message"]


def test_bearer_credentials_follow_rfc_6750_exactly(srv, rt):
    from starlette.requests import Request


    settings = rt.settings
    try:
        settings.api_token = SecretStr("s3cret-token")
        ok = ("Bearer s3cret-token", "bearer s3cret-token")  # the scheme is case-insensitive (RFC 7235)
        bad = ("Bearer  s3cret-token", "Bearer\ts3cret-token", "Bearer s3cret-token x", "Bearers3cret-token",
               "Basic s3cret-token", "Bearer s3cret-tokeN", "s3cret-token")
        for value in ok:
            assert httpx.get(srv.url + "/v1/model", headers={"Authorization": value}).status_code == 200, value
        for value in bad:
            assert httpx.get(srv.url + "/v1/model", headers={"Authorization": value}).status_code == 401, value
        # A trailing space never reaches the app over HTTP (field values exclude surrounding whitespace), but
        # the parser refuses it too.
        scope = {"type": "http", "headers": [(b"authorization", b"Bearer s3cret-token ")], "app": srv.app}
        with pytest.raises(Unauthorized):
            import asyncio

            asyncio.run(require_token(Request(scope)))
    finally:
        settings.api_token = None


# -- 6. Open Inference Protocol v2 ---------------------------------------------------------------------------

def test_v2_server_metadata_and_protocol_error_bodies(srv, rt):
    assert httpx.get(srv.url + "/v2").json() == {"name": "planner_service", "version": __version__,
                                                 "extensions": ["binary_tensor_data", "model_configuration",
                                                                "statistics"]}
    r = httpx.get(srv.url + "/v2/models/nope")
    assert r.status_code == 404 and r.json() == {"error": "unknown model 'nope'; this server serves "
                                                          f"{rt.model_info['name']!r}"}
    assert httpx.get(srv.url + "/v2/models/nope/ready").json()["error"].startswith("unknown model")
    assert isinstance(httpx.get(srv.url + "/v2/no/such/route").json()["error"], str)
    assert httpx.get(srv.url + "/v1/nope").json()["error"]["code"] == "not_found"  # /v1 keeps its shape


def test_tritonclient_drives_health_readiness_and_metadata(srv, rt):
    http = pytest.importorskip("tritonclient.http")
    client = http.InferenceServerClient(srv.url.removeprefix("http://"))
    try:
        name = rt.model_info["name"]
        assert client.is_server_live() and client.is_server_ready()
        meta = client.get_server_metadata()
        assert meta["name"] == "planner_service" and "binary_tensor_data" in meta["extensions"]
        model = client.get_model_metadata(name)
        assert model["name"] == name and model["outputs"][0]["shape"] == [12, 3]
        assert client.is_model_ready(name) and not client.is_model_ready("nope")
        from tritonclient.utils import InferenceServerException

        with pytest.raises(InferenceServerException, match="unknown model"):
            client.get_model_metadata("nope")
    finally:
        client.close()


def test_every_plan_answer_is_on_time_under_concurrent_load(srv, rt, images):
    """Many clients at once with tight deadlines: each is answered 200 in time or 503, never a late 200."""
    def one(i):
        t0 = time.monotonic()
        r = post(srv, "/v1/plan", files=multipart({"ego_states": EGO, "seed": i, "timeout_ms": 250}, images))
        return r.status_code, r.json(), time.monotonic() - t0

    with ThreadPoolExecutor(8) as pool:
        results = list(pool.map(one, range(16)))
    for status, body, elapsed in results:
        assert status in (200, 503), body
        if status == 200:
            assert body["timing_ms"]["total"] < 255  # the server clock: by the deadline (+ response shaping)
        else:
            assert body["error"]["code"] in ("deadline", "deadline_unmeetable", "queue_full", "busy")
    assert np.isfinite([b["timing_ms"]["total"] for s, b, _ in results if s == 200]).all()


def test_the_server_decides_by_the_response_margin_before_the_clients_deadline():
    """The plan-or-503 decision is due response_margin_ms before the deadline, so shaping and sending the answer
    (and an overloaded event loop's wait before it sees the request) still fit inside the client's deadline."""
    from types import SimpleNamespace


    settings = Settings(response_margin_ms=15.0, default_timeout_ms=450.0)
    request = SimpleNamespace(app=SimpleNamespace(state=SimpleNamespace(runtime=SimpleNamespace(settings=settings))),
                              scope={"state": {"t_arrival": 100.0}})
    assert deadline(request, None, None) == pytest.approx(100.0 + 0.435)
    assert deadline(request, 200.0, 300.0) == pytest.approx(100.0 + 0.185)  # the stricter one, less the margin
