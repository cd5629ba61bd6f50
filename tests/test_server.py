"""The service end to end: a real uvicorn server on loopback, a tiny checkpoint, the Python client and raw HTTP."""

import base64
import json
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from pydantic import SecretStr

from planner_service.cli import main
from planner_service.client import PlannerClient, PlannerError, sample_ego_states, sample_images
from planner_service.config import CAMERAS, preset
from planner_service.model.seeded import seeded_model
from planner_service.planner import Planner

W, H = 130, 74  # covers the tiny preset's 65x37 resize
EGO = sample_ego_states()


class GatedPlanner:
    """The real planner behind a gate a test can close, recording the seeds it computed."""

    def __init__(self, planner):
        self.planner, self.gate, self.waiting = planner, threading.Event(), threading.Event()
        self.gate.set()
        self.seeds: list[int] = []

    def __getattr__(self, name):
        return getattr(self.planner, name)

    def plan(self, mosaics, ego_states, seeds, abort=None):
        self.waiting.set()
        assert self.gate.wait(30)
        self.waiting.clear()
        self.seeds += seeds
        return self.planner.plan(mosaics, ego_states, seeds, abort=abort)


@pytest.fixture(scope="module")
def served(serve):
    return serve(max_body_bytes=1_000_000, max_batch_size=4, max_queue_delay_ms=2.0, max_queue_size=64)


@pytest.fixture(scope="module")
def images():
    return sample_images(W, H)


@pytest.fixture()
def client(served):
    with PlannerClient(served.url) as c:
        yield c


def current(images, t=3):
    return {c: images[f"{c}_{t}"] for c in CAMERAS}


def post(served, path, **kw):
    return httpx.post(served.url + path, timeout=30, **kw)


def multipart(request: dict, images: dict):
    return [("request", ("r.json", json.dumps(request).encode(), "application/json"))] + [
        (k, (f"{k}.jpg", v, "image/jpeg")) for k, v in images.items()]


def poses(r):
    return np.array([[p.x, p.y, p.heading] for p in r.trajectory])


# -- happy paths --------------------------------------------------------------------------------------------

def test_plan_answers_12_timed_poses_navsim_prefix_timing_and_model(client, images, served):
    r = client.plan(images, EGO, seed=11, request_id="trip-42")
    assert r.request_id == "trip-42" and r.seed == 11
    assert [p.t for p in r.trajectory] == [0.5 * (k + 1) for k in range(12)]
    assert r.navsim_trajectory == r.trajectory[:8]
    assert np.isfinite(poses(r)).all()
    t = r.timing_ms
    assert min(t.decode, t.vis_enc, t.core_gen, t.other, t.queue) >= 0
    assert t.total >= t.decode + t.vis_enc + t.core_gen + t.other + t.queue - 1e-3
    info = served.rt.planner.info
    assert r.model.model_dump() == {"name": info.name, "version": info.version, "sha256": info.sha256,
                                    "trained": False}


def test_same_seed_same_trajectory_and_a_missing_seed_is_drawn_and_returned(client, images):
    a, b = client.plan(images, EGO, seed=5), client.plan(images, EGO, seed=5)
    np.testing.assert_array_equal(poses(a), poses(b))
    c = client.plan(images, EGO)
    replay = client.plan(images, EGO, seed=c.seed)
    np.testing.assert_array_equal(poses(c), poses(replay))
    assert not np.allclose(poses(a), poses(client.plan(images, EGO, seed=6)))


def test_base64_json_body_plans_exactly_like_multipart(served, client, images):
    ref = client.plan(images, EGO, seed=3)
    body = {"ego_states": EGO, "seed": 3, "images": {k: base64.b64encode(v).decode() for k, v in images.items()}}
    r = post(served, "/v1/plan", json=body)
    assert r.status_code == 200, r.text
    got = np.array([[p["x"], p["y"], p["heading"]] for p in r.json()["trajectory"]])
    np.testing.assert_array_equal(got, poses(ref))


def test_offline_plan_command_prints_what_the_server_answers(client, images, ckpt, tmp_path, capsys):
    for key, data in images.items():
        (tmp_path / f"{key}.jpg").write_bytes(data)
    (tmp_path / "request.json").write_text(json.dumps({"ego_states": EGO, "seed": 8}))
    assert main(["plan", "--checkpoint", str(ckpt), "--images", str(tmp_path), "--request",
                 str(tmp_path / "request.json"), "--warmup", "0"]) == 0
    offline = json.loads(capsys.readouterr().out)
    online = client.plan(images, EGO, seed=8)
    assert offline["seed"] == 8 and offline["model"] == online.model.model_dump()
    got = np.array([[p["x"], p["y"], p["heading"]] for p in offline["trajectory"]])
    np.testing.assert_allclose(got, poses(online), atol=1e-5)
    (tmp_path / "front_0.jpg").unlink()
    assert main(["plan", "--checkpoint", str(ckpt), "--images", str(tmp_path), "--warmup", "0"]) == 1
    assert "front_0" in capsys.readouterr().err


def test_streaming_pads_then_fills_the_history_and_equals_the_full_plan(client, images):
    vid = "veh-stream-1"
    for t in range(4):
        r = client.plan_vehicle(vid, current(images, t), EGO[t], timestamp=10.0 + 0.5 * t, seed=21)
        assert (r.history_frames, r.history_padded, r.history_reset) == (t + 1, t < 3, t == 0)
        assert r.vehicle_id == vid
        if t == 0:  # one frame: the oldest (only) frame repeated 4 times, as if sent so
            padded = {f"{c}_{k}": images[f"{c}_0"] for c in CAMERAS for k in range(4)}
            np.testing.assert_allclose(poses(r), poses(client.plan(padded, EGO, seed=21)), atol=1e-6)
    np.testing.assert_allclose(poses(r), poses(client.plan(images, EGO, seed=21)), atol=1e-6)
    assert client.end_session(vid) and not client.end_session(vid)
    again = client.plan_vehicle(vid, current(images), EGO[0], timestamp=12.5)
    assert again.history_reset and again.history_frames == 1


def test_streaming_refuses_out_of_order_frames_and_a_gap_restarts_history(client, images):
    vid = "veh-order"
    client.plan_vehicle(vid, current(images), EGO[0], timestamp=1.0)
    client.plan_vehicle(vid, current(images), EGO[0], timestamp=1.5)
    with pytest.raises(PlannerError) as e:
        client.plan_vehicle(vid, current(images), EGO[0], timestamp=1.5)
    assert (e.value.status, e.value.code, e.value.detail["field"]) == (409, "out_of_order", "timestamp")
    assert client.plan_vehicle(vid, current(images), EGO[0], timestamp=2.0).history_frames == 3
    r = client.plan_vehicle(vid, current(images), EGO[0], timestamp=60.0)
    assert r.history_reset and r.history_frames == 1


def test_streaming_sessions_expire_and_are_bounded(client, images, served):
    sessions = served.rt.sessions
    ttl, limit = sessions.ttl_s, sessions.max_vehicles
    try:
        sessions.ttl_s = 0.3
        client.plan_vehicle("veh-ttl", current(images), EGO[0], timestamp=1.0)
        time.sleep(0.4)
        assert client.plan_vehicle("veh-ttl", current(images), EGO[0], timestamp=1.5).history_reset
        sessions.ttl_s, sessions.max_vehicles = ttl, len(sessions)
        with pytest.raises(PlannerError) as e:
            client.plan_vehicle("veh-new", current(images), EGO[0], timestamp=1.0)
        assert (e.value.status, e.value.code) == (503, "session_limit") and "retry-after" in e.value.headers
    finally:
        sessions.ttl_s, sessions.max_vehicles = ttl, limit


def test_concurrent_clients_are_all_answered_with_their_own_plan(served, images):
    seeds = list(range(100, 124))
    with PlannerClient(served.url) as c:
        expected = {s: poses(c.plan(images, EGO, seed=s)) for s in seeds[:4]}

    def one(seed):
        with PlannerClient(served.url) as c:
            return seed, c.plan(images, EGO, seed=seed, request_id=f"req-{seed}")

    with ThreadPoolExecutor(8) as pool:
        results = list(pool.map(one, seeds))
    assert [r.request_id for _, r in results] == [f"req-{s}" for s in seeds]
    assert len({poses(r).tobytes() for _, r in results}) == len(seeds)  # distinct seeds, distinct plans
    for s, r in results:
        assert r.seed == s
        if s in expected:  # batched or not, a seed gives its trajectory
            np.testing.assert_allclose(poses(r), expected[s], atol=1e-4)


# -- bad input --------------------------------------------------------------------------------------------

def _drop(d, k):
    return {x: v for x, v in d.items() if x != k}


BAD_PLAN = {
    "missing image": (lambda im: _drop(im, "rear_2"), {}, 422, "missing_image", {"camera": "rear", "frame": 2}),
    "unknown camera": (lambda im: {**im, "roof_0": im["front_0"]}, {}, 422, "unknown_image", {}),
    "frame out of range": (lambda im: {**im, "front_4": im["front_0"]}, {}, 422, "unknown_image",
                           {"camera": "front", "frame": 4}),
    "undecodable": (lambda im: {**im, "front_1": b"\xff\xd8garbage"}, {}, 400, "undecodable",
                    {"camera": "front", "frame": 1, "field": "front_1"}),
    "not an image": (lambda im: {**im, "rear_left_3": b"hello"}, {}, 400, "unsupported_format",
                     {"camera": "rear_left", "frame": 3}),
    "tiny image": (lambda im: {**im, "front_right_0": sample_images(40, 20, history=1)["front_left_0"]}, {}, 422,
                   "image_too_small", {"camera": "front_right", "frame": 0}),
    "3 ego states": (None, {"ego_states": EGO[:3]}, 422, "invalid_input", {"field": "ego_states"}),
    "speed out of range": (None, {"ego_states": [{**EGO[0], "velocity": [75.0, 0]}] * 4}, 422, "invalid_input",
                           {"field": "request.ego_states.0.velocity.0"}),
    "unknown field": (None, {"ego_states": EGO, "priority": 1}, 422, "invalid_input", {"field": "request.priority"}),
    "negative seed": (None, {"ego_states": EGO, "seed": -1}, 422, "invalid_input", {"field": "request.seed"}),
    "timeout over max": (None, {"ego_states": EGO, "timeout_ms": 1e9}, 422, "invalid_input", {"field": "timeout_ms"}),
}


@pytest.mark.parametrize("case", list(BAD_PLAN))
def test_bad_plan_input_gets_a_json_error_naming_field_camera_frame(served, images, case):
    edit, request, status, code, detail = BAD_PLAN[case]
    r = post(served, "/v1/plan", files=multipart({"ego_states": EGO, **request}, edit(images) if edit else images))
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["code"] == code and err["message"]
    assert {k: err.get(k) for k in detail} == detail
    assert "Traceback" not in r.text


def test_nan_and_infinity_in_json_are_refused(served, images):
    raw = json.dumps({"ego_states": EGO}).replace("8.0", "NaN", 1).encode()
    r = post(served, "/v1/plan", files=[("request", ("r.json", raw, "application/json"))] + multipart({}, images)[1:])
    assert r.status_code == 422 and r.json()["error"]["field"] == "request.ego_states.0.velocity.0"
    body = json.dumps({"ego_states": EGO, "images": {}}).replace("0.0", "Infinity", 1)
    r = post(served, "/v1/plan", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422 and "velocity" in r.json()["error"]["field"]


@pytest.mark.parametrize("kw, status, code", [
    ({"content": b"{nope", "headers": {"content-type": "application/json"}}, 400, "malformed_request"),
    ({"content": b"hello", "headers": {"content-type": "text/plain"}}, 415, "unsupported_media_type"),
    ({"content": b"--x\r\nbroken", "headers": {"content-type": "multipart/form-data; boundary=x"}}, 400,
     "malformed_request"),
    ({"json": {"ego_states": []}, "headers": {"x-request-timeout-ms": "soon"}}, 400, "malformed_request"),
    ({"json": {"ego_states": []}, "headers": {"x-request-id": "has spaces in it"}}, 400, "malformed_request"),
])
def test_malformed_bodies_and_headers_are_400_or_415(served, kw, status, code):
    r = post(served, "/v1/plan", **kw)
    assert r.status_code == status and r.json()["error"]["code"] == code, r.text


def test_streaming_bad_input_names_the_camera(served, images):
    frames = {**current(images), "front": b"garbage"}
    req = {"timestamp": 1.0, "ego_state": EGO[0]}
    r = post(served, "/v1/vehicles/veh-bad/plan", files=multipart(req, frames))
    assert r.status_code == 400 and r.json()["error"]["camera"] == "front"
    r = post(served, "/v1/vehicles/veh-bad/plan", files=multipart(req, _drop(current(images), "rear")))
    assert r.status_code == 422 and r.json()["error"]["camera"] == "rear"
    r = post(served, "/v1/vehicles/veh-bad/plan", files=multipart({**req, "timestamp": float("nan")}, current(images)))
    assert r.status_code == 422
    r = post(served, "/v1/vehicles/bad id!/plan", files=multipart(req, current(images)))
    assert r.status_code == 422 and r.json()["error"]["field"] == "path.vehicle_id"


def test_body_over_the_limit_is_413_before_parsing_declared_or_chunked(served):
    r = post(served, "/v1/plan", content=b"x" * 1_000_001, headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"

    def chunks():  # no Content-Length: counted as it streams
        for _ in range(18):
            yield b"x" * 65536

    r = post(served, "/v1/plan", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and "limit" in r.json()["error"]["message"]


# -- auth, metadata, metrics ----------------------------------------------------------------------------------

def test_bearer_auth_guards_every_route_but_the_health_probes(served, images):
    settings = served.rt.settings
    try:
        settings.api_token = SecretStr("s3cret-token")
        for path in ("/v1/model", "/metrics", "/openapi.json", f"/v2/models/{served.rt.model_info['name']}"):
            r = httpx.get(served.url + path)
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", path
        r = post(served, "/v1/plan", files=multipart({"ego_states": EGO}, images),
                 headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized"
        assert httpx.get(served.url + "/v2/health/live").status_code == 200
        assert httpx.get(served.url + "/v2/health/ready").status_code == 200
        with PlannerClient(served.url, token="s3cret-token") as c:
            assert c.plan(images, EGO, seed=1).seed == 1
            assert 'planner_request_failures_total{reason="unauthorized"}' in c.metrics()
    finally:
        settings.api_token = None
    assert httpx.get(served.url + "/v1/model").status_code == 200


def _metric(text, name):
    for line in text.splitlines():
        if line.startswith(name + " ") or line.startswith(name + "{") and line.split(" ")[0] == name:
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def _requests(text, **labels):
    """planner_requests_total summed over the samples whose labels include `labels`."""
    from prometheus_client.parser import text_string_to_metric_families

    return sum(s.value for f in text_string_to_metric_families(text) if f.name == "planner_requests"
               for s in f.samples if s.name == "planner_requests_total" and labels.items() <= s.labels.items())


def test_metrics_are_present_and_count_requests(client, images, served):
    before = client.metrics()
    client.plan(images, EGO, seed=2)
    post(served, "/v1/plan", files=multipart({"ego_states": EGO[:1]}, images))
    after = client.metrics()
    for code in ("200", "422"):
        assert _requests(after, handler="/v1/plan", method="POST", code=code) >= \
            _requests(before, handler="/v1/plan", method="POST", code=code) + 1, code
    for name in ('planner_request_failures_total{reason="invalid_input"}',
                 'planner_request_duration_seconds_count{handler="/v1/plan",method="POST"}',
                 "planner_queue_duration_seconds_count", "planner_decode_duration_seconds_count",
                 'planner_stage_duration_seconds_count{stage="vis_enc"}', "planner_batch_size_count"):
        assert _metric(after, name) >= _metric(before, name) + 1, name
    for name in ("planner_inflight_requests", "planner_queue_size", "planner_active_sessions"):
        assert name in after
    info = served.rt.model_info
    assert f'planner_model_info{{name="{info["name"]}",sha256="{info["sha256"]}",trained="false",' in after
    assert 'le="0.5"' in after and "veh-" not in after  # budget buckets; no vehicle ids as labels


def test_start_up_says_when_one_plan_outlasts_the_default_deadline(serve, caplog):
    with caplog.at_level(logging.WARNING, logger="planner_service.server.app"):
        slow = serve(warmup_iters=2, default_timeout_ms=1.0)  # no plan fits in 1 ms
    assert slow.rt.startup["default_deadline_fits"] is False
    with PlannerClient(slow.url) as c:
        assert c.model()["startup"]["default_deadline_fits"] is False
    assert any("more than default_timeout_ms (1)" in r.getMessage() for r in caplog.records)
    slow.stop()
    assert serve(warmup_iters=2).rt.startup["default_deadline_fits"] is True  # 10 s


def test_model_metadata_endpoints(client, served):
    m = client.model()
    assert m["trained"] is False and m["config"]["preset"] == "tiny" and m["branches"] == ["action"]
    assert m["startup"]["self_check"]["max_rel_diff"] <= m["startup"]["self_check"]["tolerance"]
    name = m["name"]
    r = httpx.get(f"{served.url}/v2/models/{name}").json()
    assert r["name"] == name and r["outputs"][0]["shape"] == [12, 3]
    assert httpx.get(f"{served.url}/v2/models/{name}/ready").json() == {"name": name, "ready": True}
    assert httpx.get(f"{served.url}/v2/models/other/ready").status_code == 404
    r = httpx.get(served.url + "/no/such/route")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"


def test_openapi_documents_the_response_models_and_both_body_forms(served):
    spec = httpx.get(served.url + "/openapi.json").json()
    plan = spec["paths"]["/v1/plan"]["post"]
    assert set(plan["requestBody"]["content"]) == {"multipart/form-data", "application/json"}
    assert plan["responses"]["200"]["content"]["application/json"]["schema"]["$ref"].endswith("/PlanResponse")
    for name in ("PlanResponse", "VehiclePlanResponse", "PlanRequest", "EgoState", "ErrorResponse"):
        assert name in spec["components"]["schemas"]


# -- the engine setting ---------------------------------------------------------------------------------------

def test_model_card_of_a_planner_built_in_memory_is_served(serve, images):
    cfg = preset("tiny")
    planner = Planner(seeded_model(cfg, 0, branches=("action",)), cfg)
    s = serve(checkpoint=None, warmup_iters=0, planner_factory=lambda: planner)
    try:
        with PlannerClient(s.url) as c:
            m = c.model()
            r = c.plan(images, EGO, seed=3)
        assert m["name"] == "sv-wam-tiny-in-memory" and m["trained"] is False and m["engine"] == "eager"
        assert m["startup"]["self_check"]["ok"] is True and r.model.name == m["name"]
    finally:
        s.stop()


def test_engine_cuda_graph_on_a_cpu_fails_start_up_clearly(serve, caplog):
    s = serve(warmup_iters=0, engine="cuda-graph", ready=False)
    try:
        s.wait_failed()
        assert httpx.get(s.url + "/v2/health/ready").status_code == 503
        assert "engine 'cuda-graph' needs a CUDA device" in caplog.text
    finally:
        s.stop()


@pytest.mark.slow
def test_engine_compile_serves_the_eager_trajectories_within_the_self_check_tolerance(serve, images, served):
    s = serve(engine="compile", ready=False)
    try:
        s.wait_ready(timeout=600)  # warm-up compiles every graph size
        with PlannerClient(s.url) as c, PlannerClient(served.url) as eager:
            m = c.model()
            assert m["engine"] == "compile" and m["startup"]["self_check"]["ok"] is True
            assert "engine_vs_eager" in m["startup"]["self_check"]
            for seed in (1, 2):
                got, want = poses(c.plan(images, EGO, seed=seed)), poses(eager.plan(images, EGO, seed=seed))
                np.testing.assert_allclose(got, want, rtol=0, atol=1e-3 * max(1.0, np.abs(want).max()))
    finally:
        s.stop()


def test_client_sends_its_timeout_as_the_header_so_an_unmeetable_request_is_refused_before_upload(client, images):
    client.plan(images, EGO, seed=1)  # the service has measured its time for this endpoint
    with pytest.raises(PlannerError) as err:
        client.plan(images, EGO, seed=1, timeout_ms=1)
    assert err.value.status == 503 and err.value.code == "deadline_unmeetable"
