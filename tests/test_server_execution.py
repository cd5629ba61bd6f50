"""The service's execution end to end: readiness after load, warm-up and self-check, the queue bound, deadlines
that expire before compute, and the drain on SIGTERM (in a subprocess, with its exit status)."""

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from planner_service.client import PlannerClient
from planner_service.planner import Planner
from test_server import EGO, GatedPlanner, _metric, images, multipart, post  # noqa: F401 - images: a fixture

# -- execution: readiness, queue bound, deadlines, drain --------------------------------------------------

@pytest.fixture()
def gated(serve, ckpt):
    """A server whose load waits for `load_gate` and whose planner computes only when `planner.gate` is open."""
    load_gate = threading.Event()
    box = {}

    def factory():
        assert load_gate.wait(30)
        box["planner"] = GatedPlanner(Planner.from_checkpoint(ckpt))
        return box["planner"]

    s = serve(planner_factory=factory, ready=False, max_queue_size=1, retry_after_s=2)
    s.load_gate, s.box = load_gate, box
    yield s
    load_gate.set()
    if "planner" in box:
        box["planner"].gate.set()
    s.stop()


def test_ready_only_after_load_warm_up_and_self_check_and_503_while_draining(gated, images):
    with PlannerClient(gated.url) as c:
        assert c.live() and not c.ready()
        r = post(gated, "/v1/plan", files=multipart({"ego_states": EGO}, images))
        assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready" and r.headers["retry-after"] == "2"
        gated.load_gate.set()
        gated.wait_ready()
        assert c.ready() and gated.rt.startup["warmup_ms"] and gated.rt.startup["self_check"]
        gated.rt.begin_drain()
        assert not c.ready() and c.live()
        assert c.plan(images, EGO, seed=1).seed == 1  # accepted work still completes while draining


def test_a_checkpoint_that_fails_verification_leaves_the_server_unready_and_not_live(serve, ckpt, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(ckpt, bad)
    with open(bad / "model.safetensors", "r+b") as f:  # one flipped byte: the manifest hash no longer matches
        f.seek(-1, 2)
        last = f.read(1)
        f.seek(-1, 2)
        f.write(bytes([last[0] ^ 1]))
    s = serve(checkpoint=bad, warmup_iters=0, ready=False)
    try:
        s.wait_failed()
        assert httpx.get(s.url + "/v2/health/live").status_code == 503
        assert httpx.get(s.url + "/v2/health/ready").status_code == 503
        assert post(s, "/v1/plan", json={}).json()["error"]["code"] == "not_ready"
    finally:
        s.stop()


def test_full_queue_answers_503_with_retry_after(gated, images):
    gated.load_gate.set()
    gated.wait_ready()
    planner = gated.box["planner"]
    planner.gate.clear()
    with ThreadPoolExecutor(2) as pool:
        body = multipart({"ego_states": EGO, "timeout_ms": 9_000}, images)
        running = pool.submit(post, gated, "/v1/plan", files=body)
        assert planner.waiting.wait(10)
        queued = pool.submit(post, gated, "/v1/plan", files=body)
        for _ in range(500):
            if gated.rt.worker.queued == 1:
                break
            time.sleep(0.01)
        r = post(gated, "/v1/plan", files=body)
        assert r.status_code == 503 and r.json()["error"]["code"] == "queue_full" and r.headers["retry-after"] == "2"
        req = httpx.Request("POST", gated.url + "/v1/plan", files=body)
        head = (f"POST /v1/plan HTTP/1.1\r\nHost: x\r\ncontent-type: {req.headers['content-type']}\r\n"
                f"content-length: {len(req.read())}\r\n\r\n").encode()
        with socket.create_connection(("127.0.0.1", gated.port), timeout=10) as sock:
            sock.sendall(head)  # the queue is full: refused before any of the body is sent or decoded
            assert sock.recv(4096).startswith(b"HTTP/1.1 503")
        planner.gate.set()
        assert running.result().status_code == 200 and queued.result().status_code == 200
    assert 'planner_request_failures_total{reason="queue_full"} 2.0' in gated.rt.metrics.render().decode()


def test_expired_deadline_is_503_at_the_deadline_and_never_computed(gated, images):
    gated.load_gate.set()
    gated.wait_ready()
    planner = gated.box["planner"]
    planner.gate.clear()
    gated.rt.admission.enabled = False  # the deadline's own path: admission's estimates would refuse it at arrival
    with ThreadPoolExecutor(2) as pool:
        running = pool.submit(post, gated, "/v1/plan", files=multipart({"ego_states": EGO, "seed": 1}, images))
        assert planner.waiting.wait(10)
        late = pool.submit(post, gated, "/v1/plan", files=multipart({"ego_states": EGO, "seed": 2}, images),
                           headers={"X-Request-Timeout-Ms": "150"})
        r = late.result(timeout=10)  # answered while the worker is still busy with the first request
        assert not planner.gate.is_set()
        planner.gate.set()
        assert running.result().status_code == 200
    assert r.status_code == 503 and r.json()["error"] == {"code": "deadline", "message": "Request timeout expired"}
    time.sleep(0.2)  # the worker has popped and skipped the cancelled job by now
    assert 2 not in planner.seeds and gated.rt.worker.queued == 0


def serve_subprocess(ckpt, **env_settings):
    """`planner-service serve` as its own process, ready; (proc, url)."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    env = {**os.environ, "PLANNER_CHECKPOINT": str(ckpt), "PLANNER_PORT": str(port), "PLANNER_WARMUP_ITERS": "1",
           "PLANNER_LOG_LEVEL": "warning", "PLANNER_HEALTH_PORT": "0",  # a free one: never a port in use
           **{f"PLANNER_{k.upper()}": str(v) for k, v in env_settings.items()}}
    proc = subprocess.Popen([sys.executable, "-m", "planner_service.cli", "serve"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        assert time.monotonic() < deadline and proc.poll() is None, "server did not become ready"
        try:
            if httpx.get(url + "/v2/health/ready").status_code == 200:
                return proc, url
        except httpx.TransportError:
            pass
        time.sleep(0.1)


def wait_inflight(url, n, timeout=20):
    """Until n plan requests are in flight (the scrape itself counts one)."""
    deadline = time.monotonic() + timeout
    while _metric(httpx.get(url + "/metrics").text, "planner_inflight_requests") < n + 1:
        assert time.monotonic() < deadline, "requests did not arrive"
        time.sleep(0.02)


def test_sigterm_drains_queued_and_in_flight_work_then_exits_0(ckpt, images):
    proc, url = serve_subprocess(ckpt, max_batch_size=8, max_queue_delay_ms=1500)
    try:
        body = multipart({"ego_states": EGO, "timeout_ms": 10_000}, images)
        with ThreadPoolExecutor(3) as pool:
            futures = [pool.submit(httpx.post, url + "/v1/plan", files=body, timeout=30) for _ in range(3)]
            wait_inflight(url, 3)  # all three sit in the worker's 1.5 s batching window
            proc.send_signal(signal.SIGTERM)
            codes = [f.result().status_code for f in futures]
        assert codes == [200, 200, 200]
        assert proc.wait(30) == 0  # a clean drain exits 0 (not by the signal: orchestrators read 143 as a kill)
        assert b"Traceback" not in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_drain_that_times_out_exits_non_zero(ckpt, images):
    proc, url = serve_subprocess(ckpt, max_batch_size=8, max_queue_delay_ms=8000, drain_timeout_s=0.2)
    try:
        body = multipart({"ego_states": EGO, "timeout_ms": 10_000}, images)
        with ThreadPoolExecutor(1) as pool:
            future = pool.submit(httpx.post, url + "/v1/plan", files=body, timeout=30)
            wait_inflight(url, 1)  # waiting in an 8 s batching window: cannot finish within 0.2 s
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(30)
            assert code == 3, (code, proc.stdout.read().decode(errors="replace")[-6000:])
            with pytest.raises(httpx.HTTPError):
                future.result().raise_for_status()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
