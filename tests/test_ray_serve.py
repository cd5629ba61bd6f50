"""The planner on Ray Serve: a real local Ray cluster, the tiny checkpoint, HTTP through Serve's proxy.

One cluster for the module (Serve's proxy on a free loopback port); each test deploys the replica count it needs.
The single-process reference is the same app (`create_app`) served in this process.
"""

import json
import os
import shutil
import signal
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml
from pydantic import SecretStr

from planner_service.client import sample_ego_states, sample_images
from planner_service.config import CAMERAS
from planner_service.server.settings import Settings

ray = pytest.importorskip("ray")  # the ray extra (in dev)
from ray import serve  # noqa: E402

from planner_service.ray.deploy import (  # noqa: E402
    APP_NAME, app_builder, build, local_cluster_env, parse_autoscale, replica_options)
from planner_service.ray.metrics import fresh, merge, stale_after_s  # noqa: E402
from planner_service.ray.router import SessionPlaces, rendezvous_rank, vehicle_id  # noqa: E402
from planner_service.server.metrics import Metrics
from planner_service.cli import main
from planner_service.server.app import create_app

W, H = 130, 74  # covers the tiny preset's 65x37 resize
EGO = sample_ego_states()
TOKEN = "fleet-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# -- without a cluster ------------------------------------------------------------------------------------

def test_rendezvous_spreads_vehicles_and_a_lost_replica_moves_only_its_own():
    replicas = ["a1", "b2", "c3"]
    vehicles = [f"car-{i}" for i in range(3000)]
    owner = {v: rendezvous_rank(v, replicas)[0] for v in vehicles}
    counts = [sum(o == r for o in owner.values()) for r in replicas]
    assert min(counts) > 850, counts  # about 1000 each
    after = {v: rendezvous_rank(v, ["a1", "c3"])[0] for v in vehicles}
    moved = [v for v in vehicles if after[v] != owner[v]]
    assert moved and all(owner[v] == "b2" for v in moved)
    assert len(moved) == counts[1]
    assert rendezvous_rank("car-1", replicas) == rendezvous_rank("car-1", list(reversed(replicas)))


def test_a_vehicle_stays_with_its_session_and_moves_once_when_its_replica_dies():
    clock = [0.0]
    places = SessionPlaces(ttl_s=30.0, max_vehicles=1000, clock=lambda: clock[0])
    vehicles = [f"car-{i}" for i in range(200)]
    first = {v: places.place(v, ["a1", "b2"]) for v in vehicles}
    assert first == {v: rendezvous_rank(v, ["a1", "b2"])[0] for v in vehicles}  # new vehicles: rendezvous
    clock[0] += 0.5
    moved = {v: places.place(v, ["b2"]) for v in vehicles}  # a1 died
    assert set(moved.values()) == {"b2"}
    for _ in range(3):  # the replacement c3 comes up and outscores b2 for about half: nobody moves back
        clock[0] += 0.5
        assert {v: places.place(v, ["b2", "c3"]) for v in vehicles} == moved
    newcomers = [f"van-{i}" for i in range(200)]
    assert {places.place(v, ["b2", "c3"]) for v in newcomers} == {"b2", "c3"}  # new vehicles use it
    clock[0] += 31.0  # idle past the replicas' session ttl: the history is gone, placed afresh
    assert places.place("car-0", ["b2", "c3"]) == rendezvous_rank("car-0", ["b2", "c3"])[0]
    assert len(places._places) <= 1000  # bounded: the least recently seen go first


def test_another_replicas_series_leave_the_scrape_after_the_stale_time():
    stale_s = stale_after_s(0.5)
    others = {"alive": (99.6, b"a 1\n"), "dead": (100.0 - stale_s - 0.1, b"b 1\n")}
    assert fresh(others, stale_s, now=100.0) == {"alive": b"a 1\n"}
    assert stale_after_s(5.0) <= 15.0  # the default push: within one 15 s scrape interval


def test_vehicle_paths_route_by_vehicle_and_the_rest_do_not():
    assert vehicle_id("/v1/vehicles/car-17/plan") == "car-17"
    assert vehicle_id("/v1/vehicles/car-17") == "car-17"
    assert vehicle_id("/v1/plan") is None and vehicle_id("/v2/health/ready") is None


def test_autoscale_and_replica_options():
    assert parse_autoscale("1:4") == (1, 4)
    for bad in ("4:1", "1", "a:b", "0:0", "-1:2"):
        with pytest.raises(ValueError):
            parse_autoscale(bad)
    gpu = replica_options(Settings(device="cuda"), autoscale=(1, 4))
    assert gpu["ray_actor_options"] == {"num_cpus": 1.0, "num_gpus": 1}
    assert gpu["autoscaling_config"]["max_replicas"] == 4 and "num_replicas" not in gpu
    cpu = replica_options(Settings(drain_timeout_s=10), replicas=3, cpus_per_replica=2)
    assert cpu["ray_actor_options"] == {"num_cpus": 2} and cpu["num_replicas"] == 3
    assert cpu["graceful_shutdown_timeout_s"] > 10  # Ray waits out the app's drain


def test_merged_metrics_label_every_sample_with_its_replica():
    a, b = Metrics(), Metrics()
    a.observe_request("/v1/plan", "POST", 200, 0.1)
    b.observe_request("/v1/plan", "POST", 503, 0.2)
    text = merge({"ra": a.render(), "rb": b.render()}).decode()
    assert 'planner_requests_total{code="200",handler="/v1/plan",method="POST",replica="ra"} 1.0' in text
    assert 'planner_requests_total{code="503",handler="/v1/plan",method="POST",replica="rb"} 1.0' in text
    assert text.count("# TYPE planner_requests_total counter") == 1
    assert 'planner_request_duration_seconds_bucket{handler="/v1/plan",le="0.25",method="POST",replica="rb"} 1.0' \
        in text


def test_serve_config_and_rayservice_manifest_deploy_this_application():
    from ray.serve.schema import ServeDeploySchema

    with open(os.path.join(REPO, "deploy", "serve.yaml")) as f:
        config = ServeDeploySchema.model_validate(yaml.safe_load(f))
    (app,) = config.applications
    assert app.import_path == "planner_service.ray.deploy:app_builder" and app.route_prefix == "/"
    planner = {d.name: d for d in app.deployments}["planner"]
    assert planner.ray_actor_options.num_gpus == 1  # one replica per GPU
    assert planner.autoscaling_config["min_replicas"] >= 1
    built = app_builder(app.args)  # the args are valid Settings
    assert built is not None
    with open(os.path.join(REPO, "deploy", "rayservice.yaml")) as f:
        manifest = yaml.safe_load(f)
    assert manifest["kind"] == "RayService"
    embedded = ServeDeploySchema.model_validate(yaml.safe_load(manifest["spec"]["serveConfigV2"]))
    assert embedded.applications[0].import_path == app.import_path
    workers = manifest["spec"]["rayClusterConfig"]["workerGroupSpecs"][0]["template"]["spec"]["containers"][0]
    assert workers["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert any(v["mountPath"] == "/checkpoint" for v in workers["volumeMounts"])


def test_the_ray_image_gives_its_nodes_what_a_local_cluster_gets():
    """deploy/Dockerfile.ray's environment (read by `ray start` on every node) has the proxy middleware and the
    proxy's start-up allowance that `serve --ray` sets for its local cluster."""
    text = Path(REPO, "deploy", "Dockerfile.ray").read_text().replace("\\\n", " ")
    env = dict(word.split("=", 1) for line in text.splitlines() if line.startswith("ENV ")
               for word in line.split()[1:])
    assert local_cluster_env().items() <= env.items()


def test_cli_scale_flags_need_ray(capsys):
    assert main(["serve", "--replicas", "2"]) == 2
    assert "--replicas: only with --ray" in capsys.readouterr().err
    assert main(["serve", "--ray", "--autoscale", "3:1"]) == 2


# -- on a local Ray cluster -------------------------------------------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster():
    """A local Ray cluster with Serve's proxy on a free port; afterwards the process is as before (Ray leaves a
    SIGTERM handler and a few environment variables behind)."""
    env, handlers = dict(os.environ), {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    os.environ.update(local_cluster_env())  # read by the proxy and controller the cluster starts
    ray.init(num_cpus=8, include_dashboard=False, log_to_driver=False)
    port = _free_port()
    serve.start(http_options={"host": "127.0.0.1", "port": port})
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        serve.shutdown()
        ray.shutdown()
        os.environ.clear()
        os.environ.update(env)
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


@pytest.fixture(scope="module")
def settings(ckpt):
    return Settings(checkpoint=ckpt, warmup_iters=1, default_timeout_ms=30_000, max_timeout_ms=30_000,
                    max_queue_size=64, api_token=SecretStr(TOKEN))  # a loaded test machine: generous deadlines


@pytest.fixture(scope="module")
def images():
    return sample_images(W, H)


def deploy(settings, **kw):
    serve.run(build(settings, metrics_push_s=0.5, **kw), name=APP_NAME, route_prefix="/")


REPLICA_ACTOR = f"SERVE_REPLICA::{APP_NAME}#planner#"  # + a replica's unique id: its actor's name


def replicas() -> set[str]:
    """The unique ids of the planner replica actors alive now."""
    return {a["name"][len(REPLICA_ACTOR):] for a in ray.util.list_named_actors(all_namespaces=True)
            if a["name"].startswith(REPLICA_ACTOR)}


def replica_actor(rid: str):
    return ray.get_actor(REPLICA_ACTOR + rid, namespace="serve")


def wait_holding(actor, n: int, timeout: float = 60) -> None:
    """Until the replica `actor` holds `n` requests at once (computing, or in the app's queue): Ray's own count,
    polled tightly, since a fast host may hold them only for a moment."""
    deadline = time.monotonic() + timeout
    while ray.get(actor.get_num_ongoing_requests.remote(), timeout=30) < n:
        assert time.monotonic() < deadline, f"the replica never held {n} requests"
        time.sleep(0.005)


def wait_replicas(n: int, timeout: float = 120) -> set[str]:
    deadline = time.monotonic() + timeout
    while True:
        status = serve.status().applications.get(APP_NAME)
        running = status and status.deployments["planner"].replica_states.get("RUNNING", 0)
        ids = replicas()
        if running == n and len(ids) == n:
            return ids
        assert time.monotonic() < deadline, f"{running} running replicas, {ids}, want {n}"
        time.sleep(0.2)


def multipart(request: dict, images: dict):
    return [("request", ("r.json", json.dumps(request).encode(), "application/json"))] + [
        (k, (f"{k}.jpg", v, "image/jpeg")) for k, v in images.items()]


def plan(url, images, seed):
    return httpx.post(url + "/v1/plan", files=multipart({"ego_states": EGO, "seed": seed}, images), headers=AUTH,
                      timeout=60)


def tick(url, images, vid, t, seed=1):
    frame = {c: images[f"{c}_{t % 4}"] for c in CAMERAS}
    body = {"timestamp": 100.0 + 0.5 * t, "ego_state": EGO[t % 4], "seed": seed}
    return httpx.post(f"{url}/v1/vehicles/{vid}/plan", files=multipart(body, frame), headers=AUTH, timeout=60)


def poses(body: dict) -> np.ndarray:
    return np.array([[p["x"], p["y"], p["heading"]] for p in body["trajectory"]])


def spread(ids: set[str], per_replica: int) -> list[str]:
    """Vehicle ids whose rendezvous owners split `per_replica` onto each of `ids`."""
    out, count = [], {r: 0 for r in ids}
    for i in range(1000):
        vid = f"car-{i}"
        owner = rendezvous_rank(vid, sorted(ids))[0]
        if count[owner] < per_replica:
            count[owner] += 1
            out.append(vid)
    assert all(c == per_replica for c in count.values())
    return out


@pytest.mark.slow
def test_plans_through_the_proxy_equal_the_single_process_server(cluster, settings, images):
    from fastapi.testclient import TestClient


    deploy(settings, replicas=2)
    assert len(wait_replicas(2)) == 2
    with ThreadPoolExecutor(4) as pool:
        answers = list(pool.map(lambda s: plan(cluster, images, s), range(50)))
    assert [r.status_code for r in answers] == [200] * 50, [r.text for r in answers if r.status_code != 200][:2]
    assert len({r.headers["x-planner-replica"] for r in answers}) == 2  # both replicas served
    app = create_app(settings)
    with TestClient(app) as local:
        while app.state.runtime.status != "ready":
            assert app.state.runtime.status != "failed"
            time.sleep(0.05)
        for seed, r in enumerate(answers):
            ref = local.post("/v1/plan", files=multipart({"ego_states": EGO, "seed": seed}, images), headers=AUTH)
            assert ref.status_code == 200
            np.testing.assert_allclose(poses(r.json()), poses(ref.json()), atol=1e-5)
            assert r.json()["seed"] == seed and r.json()["model"] == ref.json()["model"]


@pytest.mark.slow
def test_the_api_answers_through_the_proxy_as_it_does_alone(cluster, settings, images):
    """Auth, validation errors, health, model card, request ids: the app's own answers, from a replica."""
    deploy(settings, replicas=2)
    ids = wait_replicas(2)
    r = httpx.post(cluster + "/v1/plan", files=multipart({"ego_states": EGO}, images))
    assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized"
    r = httpx.post(cluster + "/v1/plan", files=multipart({"ego_states": EGO[:3]}, images), headers=AUTH)
    assert r.status_code == 422 and r.json()["error"]["field"] == "ego_states"
    r = httpx.post(cluster + "/v1/plan", headers={**AUTH, "X-Request-Timeout-Ms": "soon"}, files=multipart({}, {}))
    assert r.status_code == 400 and r.json()["error"]["field"] == "X-Request-Timeout-Ms"
    r = httpx.get(cluster + "/v1/model", headers={**AUTH, "X-Request-ID": "trip-9"})
    assert r.status_code == 200 and r.headers.get_list("x-request-id") == ["trip-9"]
    assert r.headers["x-planner-replica"] in ids and r.json()["startup"]["self_check"]["ok"]
    name = r.json()["name"]
    r = httpx.get(cluster + "/v2/health/ready")
    assert r.status_code == 200 and r.json() == {"ready": True, "status": "ready"}
    assert httpx.get(f"{cluster}/v2/models/{name}/ready", headers=AUTH).json() == {"name": name, "ready": True}
    assert httpx.get(f"{cluster}/v2/models/nope", headers=AUTH).status_code == 404
    assert "/v1/vehicles/{vehicle_id}/plan" in httpx.get(cluster + "/openapi.json", headers=AUTH).json()["paths"]
    assert httpx.delete(cluster + "/v1/vehicles/nobody", headers=AUTH).status_code == 404


@pytest.mark.slow
def test_a_streaming_vehicle_stays_on_its_replica_and_vehicles_spread(cluster, settings, images):
    deploy(settings, replicas=2)
    ids = wait_replicas(2)
    vehicles = spread(ids, 4)
    seen = {v: [] for v in vehicles}
    with ThreadPoolExecutor(4) as pool:
        for t in range(8):
            answers = list(pool.map(lambda v: tick(cluster, images, v, t), vehicles))
            for v, r in zip(vehicles, answers):
                assert r.status_code == 200, r.text
                body = r.json()
                assert body["history_frames"] == min(t + 1, 4) and body["history_reset"] == (t == 0)
                seen[v].append(r.headers["x-planner-replica"])
    for v in vehicles:
        assert set(seen[v]) == {rendezvous_rank(v, sorted(ids))[0]}  # all 8 ticks on its owner
    assert {s[0] for s in seen.values()} == ids  # the 8 vehicles use both replicas
    for v in vehicles:
        assert httpx.delete(f"{cluster}/v1/vehicles/{v}", headers=AUTH).status_code == 204  # found where it lives


@pytest.mark.slow
def test_metrics_of_every_replica_reach_one_scrape(cluster, settings, images):
    deploy(settings, replicas=2)
    ids = wait_replicas(2)
    for s in range(6):
        assert plan(cluster, images, s).status_code == 200
    deadline = time.monotonic() + 30
    while True:  # a replica's series are as fresh as its last push (0.5 s here)
        r = httpx.get(cluster + "/metrics", headers=AUTH)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
        lines = r.text.splitlines()
        built = {rid for rid in ids if any(x.startswith("planner_build_info{") and f'replica="{rid}"' in x
                                           for x in lines)}
        plans = sum(float(x.rsplit(" ", 1)[1]) for x in lines
                    if x.startswith('planner_requests_total{code="200",handler="/v1/plan",method="POST"'))
        if built == ids and plans == 6:
            break
        assert time.monotonic() < deadline, (built, plans)
        time.sleep(0.5)
    assert r.text.count("# TYPE planner_request_duration_seconds histogram") == 1
    assert httpx.get(cluster + "/metrics").status_code == 401  # the app's auth still guards it


@pytest.mark.slow
def test_a_killed_replica_moves_its_vehicles_once_and_fails_only_its_inflight(cluster, settings, images):
    """8 vehicles stream back to back (one request each in flight at any time); one replica's actor is killed and
    Ray starts a replacement. The victim's in-flight requests (at most one per vehicle) are answered 503 not_ready
    + Retry-After (or 503 deadline where Ray re-sent one to the survivor), every other answer is 200; its vehicles
    reset once, on the survivor, and stay there when the replacement comes up (which would outscore the survivor
    for about half of them); its series leave /metrics within the stale time."""
    deploy(settings, replicas=2)
    ids = wait_replicas(2)
    vehicles = spread(ids, 4)
    victim, survivor = sorted(ids)
    log, stop = {v: [] for v in vehicles}, threading.Event()

    def stream(v):
        t = 0
        while not stop.is_set():
            sent = time.monotonic()
            log[v].append((sent, tick(cluster, images, v, t)))
            t += 1

    def victim_series() -> bool:  # in a scrape's answer (a scrape that failed says nothing: True)
        r = httpx.get(cluster + "/metrics", headers=AUTH, timeout=30)
        return r.status_code != 200 or f'replica="{victim}"' in r.text

    _wait(victim_series, 30, "the victim's series never reached a scrape")
    with ThreadPoolExecutor(8) as pool:
        streams = [pool.submit(stream, v) for v in vehicles]
        _wait(lambda: all(len(x) >= 2 for x in log.values()), 60, "the vehicles did not start")
        # Killed while it holds plans: between two ticks a busy client can leave it idle, and a request that has
        # not reached a replica is retried by Ray's router elsewhere (nothing would be lost, nothing tested).
        actor = replica_actor(victim)
        wait_holding(actor, 2)
        killed = time.monotonic()
        ray.kill(actor, no_restart=True)
        _wait(lambda: all(any(sent > killed + 1 and r.status_code == 200 for sent, r in x) for x in log.values()),
              60, "not every vehicle was served after the kill")
        _wait(lambda: not victim_series(), stale_after_s(0.5) + 10, "the dead replica's series stayed in /metrics")
        replacement = wait_replicas(2) - ids
        up = time.monotonic()
        _wait(lambda: all(sum(sent > up for sent, _ in x) >= 3 for x in log.values()), 60,
              "no ticks after the replacement came up")
        stop.set()
        for f in streams:
            f.result()
    lost = 0
    for v in vehicles:
        last = None  # the replica of the vehicle's last plan
        owner = log[v][0][1].headers["x-planner-replica"]
        resets = 0
        for sent, r in log[v]:
            if r.status_code != 200:  # the request that was on the dead replica when it died
                assert owner == victim and sent < killed + 1, (v, r.status_code, r.text)
                assert r.status_code == 503, r.text
                code, where = r.json()["error"]["code"], r.headers.get("x-planner-replica")
                # the proxy's answer; or Ray re-sent it to the survivor after the victim had read its body, and
                # the survivor, waiting for a body that never comes, refuses it at its deadline
                assert (code, where) in {("not_ready", None), ("deadline", survivor)}, (code, where)
                assert code == "deadline" or r.headers["retry-after"] == "1"
                lost += 1
                continue
            where, body = r.headers["x-planner-replica"], r.json()
            assert body["history_reset"] == (where != last), (v, where, last, body)
            assert where != victim or sent < killed + 1
            assert where not in replacement, (v, where)  # nobody moves back onto the replacement
            resets += body["history_reset"]
            last = where
        assert sum(r.status_code != 200 for _, r in log[v]) <= 1  # one request in flight per vehicle
        assert resets == (2 if owner == victim else 1), (v, resets)  # its first tick, and one move at most
    assert 1 <= lost <= 4
    assert survivor in replicas()


@pytest.mark.slow
def test_autoscaling_up_and_down_under_load_answers_no_5xx_and_keeps_sessions(cluster, settings, images):
    """1 -> 2 -> 1 replicas, autoscaled on ongoing requests, while vehicles stream and plans arrive: every answer
    is 200, and a vehicle's history restarts exactly when its answer comes from a replica that does not hold its
    last frames: a move, unless it is back within session_max_gap_s on a replica that still holds its history
    (which continues it as if the frames in between were lost)."""
    # target 2: seven clients always in flight scale it up; six vehicles ticking 2 s apart keep fewer than 2 requests
    # in flight while a plan takes under ~1 s, so it scales down on a slow host too (at target 1 and 1 s apart, a
    # slow stretch of the shared host held 2 replicas past the 120 s wait)
    quick = {"min_replicas": 1, "max_replicas": 2, "initial_replicas": 1, "target_ongoing_requests": 2,
             "upscale_delay_s": 0.5, "downscale_delay_s": 2, "look_back_period_s": 2, "metrics_interval_s": 0.5}
    serve.run(build(settings, metrics_push_s=0.5, autoscale=(1, 2), autoscaling_config=quick), name=APP_NAME,
              route_prefix="/")
    (first,) = wait_replicas(1)
    vehicles = [f"van-{i}" for i in range(4)]
    log, loaded, streaming = [], threading.Event(), threading.Event()
    loaded.set()
    streaming.set()

    def stream(v):
        t = 0
        while streaming.is_set():
            r = tick(cluster, images, v, t)
            log.append((v, r.status_code, r.headers.get("x-planner-replica"),
                        r.json() if r.status_code == 200 else r.text, 100.0 + 0.5 * t))  # tick's timestamp
            t += 1
            if not loaded.is_set():
                time.sleep(2.0)  # light traffic once the plan load is gone

    def planning():
        codes = []
        while loaded.is_set():
            r = plan(cluster, images, len(codes))
            codes.append(r.status_code if r.status_code == 200 else (r.status_code, r.text[:200]))
        return codes

    with ThreadPoolExecutor(10) as pool:
        streams = [pool.submit(stream, v) for v in vehicles]
        planners = [pool.submit(planning) for _ in range(3)]
        try:
            _wait(lambda: len(replicas()) == 2, 120, "no scale-up to 2 replicas under load")
            # the vans stay where their sessions are: two more vehicles, one owned by each replica, once the proxy
            # routes to the added one (a vehicle that arrives before stays on the first, where its history is)
            _wait(lambda: httpx.get(cluster + "/v1/model", headers=AUTH, timeout=30).headers.get(
                "x-planner-replica", first) != first, 60, "the proxy never routed to the added replica")
            streams += [pool.submit(stream, v) for v in spread(replicas(), 1)]
            _wait(lambda: len({e[2] for e in log}) == 2, 60, "the added replica got no vehicle")
            loaded.clear()
            plan_codes = [c for f in planners for c in f.result()]
            _wait(lambda: len(replicas()) == 1, 120, "no scale-down to 1 replica")
            n = len(log)
            _wait(lambda: len(log) >= n + 8, 60, "no ticks after the scale-down")
        finally:
            loaded.clear()
            streaming.clear()
            for f in streams:
                f.result()
    assert plan_codes and set(plan_codes) == {200}, [c for c in plan_codes if c != 200][:5]
    bad = [entry for entry in log if entry[1] != 200]
    assert not bad, bad[:3]
    last, held = {}, {}  # vehicle -> its last replica; (vehicle, replica) -> timestamp of its last frame there
    for v, _, where, body, ts in log:
        continues = (v, where) in held and ts - held[v, where] <= settings.session_max_gap_s
        assert body["history_reset"] == (not continues), (v, where, last.get(v), held.get((v, where)), ts, body)
        last[v], held[v, where] = where, ts
    assert len(set(last.values())) == 1  # every vehicle ended on the one replica left


def _wait(condition, timeout: float, why: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, why
        time.sleep(0.2)


@pytest.mark.slow
def test_a_stopped_replica_finishes_its_inflight_and_queued_plans(cluster, settings, images):
    """Deleting the application drains its replica as SIGTERM does: the plans it holds (one computing, the rest in
    the worker's queue) are all answered 200; requests the proxy still holds get its 404."""
    deploy(settings, replicas=1)
    (rid,) = wait_replicas(1)
    # The proxy learns the new application's route a moment after its replica runs (404 until then).
    _wait(lambda: httpx.get(cluster + "/v2/health/ready", timeout=10).status_code == 200, 60, "not routed yet")

    def timed(seed):
        r = plan(cluster, images, seed)
        return r, time.monotonic()

    actor = replica_actor(rid)
    with ThreadPoolExecutor(12) as pool:
        futures = [pool.submit(timed, s) for s in range(12)]
        wait_holding(actor, 3)  # one computing, more queued
        stopping = time.monotonic()
        serve.delete(APP_NAME)  # returns once the replica has stopped
        answers = [f.result() for f in futures]
    # Every plan the replica held is answered 200, several of them while it drained; a request still in the proxy
    # when the application went (a slow machine's uploads) gets the proxy's 404, never a failed plan.
    held = [(r, done) for r, done in answers if "x-planner-replica" in r.headers]
    assert [r.status_code for r, _ in held] == [200] * len(held)
    assert {r.headers["x-planner-replica"] for r, _ in held} == {rid}
    assert all(r.status_code == 404 for r, _ in answers if "x-planner-replica" not in r.headers)
    assert sum(done > stopping for _, done in held) >= 2 and not replicas()
    logs = Path(ray._private.worker._global_node.get_logs_dir_path()) / "serve"
    (replica_log,) = logs.glob(f"replica_{APP_NAME}_planner_{rid}*.log")
    assert "Traceback" not in replica_log.read_text()  # the drain, the hub's goodbye included, logs none


@pytest.mark.slow
def test_a_replica_whose_checkpoint_fails_verification_never_takes_traffic(cluster, settings, ckpt, tmp_path):
    bad = tmp_path / "tampered"
    shutil.copytree(ckpt, bad)
    weights = bad / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte: the manifest's SHA-256 no longer matches
    weights.write_bytes(bytes(data))
    tampered = Settings(**{**settings.model_dump(exclude_unset=True), "checkpoint": bad})
    serve.delete(APP_NAME)
    with pytest.raises(RuntimeError):  # Ray gives up on the deployment: no replica ever became ready
        serve.run(build(tampered, replicas=1, max_constructor_retry_count=1), name=APP_NAME, route_prefix="/")
    _wait(lambda: not replicas(), 30, "the failed replica's actor is still there")
    r = httpx.get(cluster + "/v2/health/ready", timeout=10)
    assert r.status_code == 503 and r.json() == {"ready": False, "status": "no_replica"}
    r = httpx.post(cluster + "/v1/plan", headers=AUTH, timeout=10)
    assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready" and r.headers["retry-after"] == "1"
    assert "x-planner-replica" not in r.headers  # the serving layer's answer, in the service's error format
