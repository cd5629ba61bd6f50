"""The real-time contract end to end (docs/design.md#the-real-time-contract) on a real uvicorn server and a tiny
checkpoint.

Every answer by its deadline (503 at the deadline even while computing, work nobody waits for dropped at the
next stage boundary, a connection reset cancels), admission before the body, bounded bodies, headers, parts and
decoded bytes, corrupt images refused, streaming history changed only by accepted frames in arrival order,
strict input. Timing is made deterministic by a planner that stops at a chosen stage until the test opens it.
"""

import json
import socket
import struct
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from planner_service.client import sample_images
from planner_service.planner import Planner
from test_server import EGO, H, W, _metric, current, multipart

STAGE_TIMEOUT_S = 30


class HookedPlanner:
    """The real planner; when it reaches `hold_at` (a stage boundary) it waits for `gate` before the worker's
    check. Records the seeds of finished plans and the boundaries reached."""

    def __init__(self, planner):
        self.planner, self.gate, self.reached = planner, threading.Event(), threading.Event()
        self.hold_at, self.finished, self.stages = None, [], []

    def __getattr__(self, name):
        return getattr(self.planner, name)

    def plan(self, mosaics, ego_states, seeds, abort=None):
        def check(stage):
            self.stages.append(stage)
            if stage == self.hold_at:
                self.reached.set()
                assert self.gate.wait(STAGE_TIMEOUT_S)
            return abort(stage)

        plans = self.planner.plan(mosaics, ego_states, seeds, abort=check)
        self.finished += seeds
        return plans

    def reset(self):
        self.hold_at = None
        self.gate.set()
        self.reached.clear()
        self.finished.clear()
        self.stages.clear()


@pytest.fixture(scope="module")
def srv(serve, ckpt):
    box = {}

    def factory():
        box["planner"] = HookedPlanner(Planner.from_checkpoint(ckpt))
        return box["planner"]

    s = serve(planner_factory=factory, max_queue_size=8, header_timeout_s=0.5, max_inflight_bodies=4,
              max_body_bytes=2_000_000, max_inflight_body_bytes=8_000_000, retry_after_s=2)
    s.planner = box["planner"]
    yield s
    s.planner.gate.set()
    s.stop()


@pytest.fixture()
def rt(srv):
    srv.planner.reset()
    srv.rt.times.clear()
    srv.rt.admission.probe_after_s = 3600  # no probes: a refusal in a test is the estimate's alone
    yield srv.rt
    srv.planner.gate.set()
    srv.rt.times.clear()


@pytest.fixture(scope="module")
def images():
    return sample_images(W, H)


def post(srv, path, timeout=30, **kw):
    return httpx.post(srv.url + path, timeout=timeout, **kw)


def raw_request(path: str, request: dict, images: dict, headers: dict | None = None) -> tuple[bytes, bytes]:
    """(request head, body) of a multipart POST, to send over a socket piece by piece."""
    r = httpx.Request("POST", f"http://x{path}", files=multipart(request, images), headers=headers or {})
    body = r.read()
    head = f"POST {path} HTTP/1.1\r\nHost: x\r\n" + "".join(
        f"{k}: {v}\r\n" for k, v in r.headers.items() if k.lower() != "host") + "\r\n"
    return head.encode(), body


def connect(srv) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
    return sock


def read_response(sock: socket.socket) -> tuple[int, dict, bytes]:
    """(status, headers, body) of one response; body read to Content-Length."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        if not chunk:
            raise ConnectionError(f"closed after {data!r}")
        data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.lower(): v.strip() for k, v in (line.split(":", 1) for line in lines[1:])}
    n = int(headers.get("content-length", 0))
    while len(rest) < n:
        rest += sock.recv(65536)
    return int(lines[0].split()[1]), headers, rest[:n]


def closed(sock: socket.socket) -> bool:
    sock.settimeout(5)
    try:
        return sock.recv(1) == b""
    except ConnectionResetError:
        return True


def metrics(srv) -> str:
    return httpx.get(srv.url + "/metrics").text


def wait_for(pred, timeout=10):
    end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < end, "condition not reached"
        time.sleep(0.01)


# -- 1. deadlines hold for every stage -----------------------------------------------------------------------

def test_a_plan_still_computing_at_its_deadline_is_answered_503_then_and_its_work_dropped(srv, rt, images):
    srv.planner.hold_at, before = "prefix", metrics(srv)
    srv.planner.gate.clear()
    t0 = time.monotonic()
    r = post(srv, "/v1/plan", files=multipart({"ego_states": EGO, "seed": 41}, images),
             headers={"X-Request-Timeout-Ms": "400"})
    elapsed = time.monotonic() - t0
    assert srv.planner.reached.is_set() and not srv.planner.gate.is_set()  # answered while still computing
    assert r.status_code == 503 and r.json()["error"] == {"code": "deadline", "message": "Request timeout expired"}
    assert elapsed < 5
    srv.planner.gate.set()
    after = wait_for(lambda: _metric(metrics(srv), 'planner_plans_aborted_total{stage="prefix"}')
                     > _metric(before, 'planner_plans_aborted_total{stage="prefix"}')) or metrics(srv)
    assert 41 not in srv.planner.finished and "step" not in srv.planner.stages  # no Euler step ran
    key = 'planner_deadline_exceeded_total{stage="vis_enc"}'  # it was in the VAE stage when the deadline passed
    assert _metric(after, key) == _metric(before, key) + 1


def test_a_client_whose_connection_resets_cancels_its_queued_job(srv, rt, images):
    srv.planner.hold_at = "vis_enc"
    srv.planner.gate.clear()
    with ThreadPoolExecutor(1) as pool:
        busy = pool.submit(post, srv, "/v1/plan", files=multipart({"ego_states": EGO, "seed": 1}, images))
        assert srv.planner.reached.wait(10)
        head, body = raw_request("/v1/plan", {"ego_states": EGO, "seed": 77}, images)
        sock = connect(srv)
        sock.sendall(head + body)
        wait_for(lambda: srv.rt.worker.queued == 1)
        # The vehicle gave up: a reset (SO_LINGER 0). A plain close() is only a FIN, which HTTP/1.1 allows after a
        # complete request (a half-close): that request is still answered (tests/test_server_half_close.py).
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        sock.close()
        wait_for(lambda: 'code="499"' in metrics(srv))
        assert srv.rt.worker.queued == 0  # left the queue at once
        srv.planner.gate.set()
        assert busy.result().status_code == 200
    assert 77 not in srv.planner.finished
    assert _metric(metrics(srv), 'planner_request_failures_total{reason="cancelled"}') >= 1


def test_admission_refuses_before_the_body_is_read_when_the_header_deadline_cannot_be_met(srv, rt, images):
    for _ in range(10):
        rt.times.record(("model", 1), 2.0)  # plans measured at 2 s
    head, body = raw_request("/v1/plan", {"ego_states": EGO}, images, headers={"X-Request-Timeout-Ms": "500"})
    sock = connect(srv)
    sock.sendall(head)  # headers only: the answer comes before any of the body is sent
    status, headers, payload = read_response(sock)
    assert status == 503 and json.loads(payload)["error"]["code"] == "deadline_unmeetable"
    assert int(headers["retry-after"]) >= 2
    sock.sendall(body + b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\n\r\n")  # discarded, then the next request
    assert read_response(sock)[0] == 200
    sock.close()
    # Without the header the body's deadline decides, after parsing; a long one is still admitted.
    r = post(srv, "/v1/plan", files=multipart({"ego_states": EGO, "timeout_ms": 1500}, images))
    assert r.status_code == 503 and r.json()["error"]["code"] == "deadline_unmeetable"
    assert post(srv, "/v1/plan", files=multipart({"ego_states": EGO, "timeout_ms": 9000}, images)).status_code == 200
    text = metrics(srv)
    assert _metric(text, 'planner_deadline_exceeded_total{stage="admission"}') >= 1  # at arrival
    assert _metric(text, 'planner_deadline_exceeded_total{stage="decode"}') >= 1  # after parsing: it was decoded
    assert _metric(text, 'planner_request_failures_total{reason="admission"}') >= 2


def test_a_streaming_request_with_a_short_timeout_is_never_answered_200_late(srv, rt, images):
    srv.planner.hold_at = "step"
    srv.planner.gate.clear()
    r = post(srv, "/v1/vehicles/veh-short/plan", files=multipart({"timestamp": 1.0, "ego_state": EGO[0],
                                                                    "timeout_ms": 50}, current(images)))
    assert r.status_code == 503 and r.json()["error"]["code"] == "deadline"
    srv.planner.gate.set()


# -- 2. bounded resources ------------------------------------------------------------------------------------

def test_stalled_uploads_are_capped_and_answered_at_their_deadline_and_closed(srv, rt, images):
    head, body = raw_request("/v1/plan", {"ego_states": EGO}, images, headers={"X-Request-Timeout-Ms": "1500"})
    stalled = []
    for _ in range(4):  # max_inflight_bodies: each sends all but the last byte, then stalls
        sock = connect(srv)
        sock.sendall(head + body[:-1])
        stalled.append(sock)
    wait_for(lambda: _metric(metrics(srv), "planner_inflight_bodies") == 4)
    r = post(srv, "/v1/plan", files=multipart({"ego_states": EGO}, images))
    assert r.status_code == 503 and r.json()["error"]["code"] == "busy" and r.headers["retry-after"] == "2"
    for sock in stalled:
        status, headers, payload = read_response(sock)
        assert status == 503 and json.loads(payload)["error"]["code"] == "deadline" and closed(sock)
    wait_for(lambda: _metric(metrics(srv), "planner_inflight_bodies") == 0)
    assert post(srv, "/v1/plan", files=multipart({"ego_states": EGO}, images)).status_code == 200
    assert _metric(metrics(srv), 'planner_deadline_exceeded_total{stage="upload"}') >= 4


def test_a_connection_that_does_not_finish_its_headers_is_closed_with_408(srv, rt):
    sock = connect(srv)
    sock.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-")  # slowloris: the rest never comes
    status, _, payload = read_response(sock)
    assert status == 408 and json.loads(payload)["error"]["code"] == "request_timeout" and closed(sock)
    idle = connect(srv)
    assert closed(idle)  # connects and sends nothing: closed too
    assert httpx.get(srv.url + "/v2/health/ready").status_code == 200


def test_a_request_that_is_not_valid_http_is_a_json_400_and_its_connection_closed(srv, rt):
    before = _metric(metrics(srv), 'planner_request_failures_total{reason="malformed_request"}')
    for head in (b"GET /v1/model HTTP/1.1\r\nHost: x\r\nRequest ID: 1\r\n\r\n",  # a space in a name
                 b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Length: twelve\r\n\r\n{}",
                 b"GET /v2 HTTP/1.1\r\nHost: x\r\nRequest ID: 1\r\n\r\n"):
        sock = connect(srv)
        sock.sendall(head)
        status, headers, payload = read_response(sock)
        assert status == 400 and headers["content-type"] == "application/json" and closed(sock)
        error = json.loads(payload)["error"]
        if head.startswith(b"GET /v2 "):  # the Open Inference Protocol's error body
            assert isinstance(error, str) and "not valid HTTP" in error
        else:
            assert error["code"] == "malformed_request"
    assert _metric(metrics(srv), 'planner_request_failures_total{reason="malformed_request"}') == before + 3


def uploading(srv, head: bytes) -> socket.socket:
    """A connection that has sent `head` and sends its body slowly: a small send buffer, so the kernel cannot
    hold the body on the client's behalf and what the server does with it shows."""
    sock = connect(srv)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 65536)
    sock.sendall(head)
    return sock


def test_a_body_refused_by_its_declared_length_is_drained_so_the_client_reads_the_413_not_a_reset(srv, rt):
    size = srv.rt.settings.max_body_bytes + 100_000  # over the limit: refused from Content-Length at once
    sock = uploading(srv, f"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                          f"Content-Length: {size}\r\n\r\n".encode())
    sock.sendall(b"x" * size)  # a server that closes while the body still arrives resets it: EPIPE / ECONNRESET
    status, headers, payload = read_response(sock)
    assert status == 413 and json.loads(payload)["error"]["code"] == "payload_too_large"
    assert headers["connection"] == "close"
    assert sock.recv(1) == b""  # a FIN after the answer, never a reset
    assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) == 0
    sock.close()


def test_an_upload_past_its_deadline_is_answered_and_its_rest_drained(srv, rt, images):
    head, body = raw_request("/v1/plan", {"ego_states": EGO}, images, headers={"X-Request-Timeout-Ms": "300"})
    sock = uploading(srv, head + body[:100])
    time.sleep(0.5)  # the deadline passes during the upload: 503 deadline, the connection closes
    sock.sendall(body[100:] + b"y" * 1_000_000)  # a client that sends on (and more) is drained, not reset
    status, _, payload = read_response(sock)
    assert status == 503 and json.loads(payload)["error"]["code"] == "deadline"
    assert sock.recv(1) == b""
    assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) == 0  # no reset came (EPIPE once one has)
    sock.close()


@pytest.mark.parametrize("path, headers, status", [
    ("/v1/plan", {"X-Request-ID": "not valid"}, 400), ("/v2/models/nope/infer", {}, 404)])
def test_an_answer_before_the_body_keeps_the_connection_for_the_next_request(srv, rt, images, path, headers,
                                                                            status):
    head, body = raw_request(path, {"ego_states": EGO}, images, headers=headers)
    sock = uploading(srv, head)
    got, answer_headers, _ = read_response(sock)  # from the head alone, before the body is read
    assert got == status and "connection" not in answer_headers
    sock.sendall(body)  # discarded as it arrives
    time.sleep(2 * srv.rt.settings.header_timeout_s)  # idle: the keep-alive timer's, not the header timer's
    sock.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\n\r\n")
    status, _, payload = read_response(sock)
    assert status == 200 and json.loads(payload) == {"live": True}
    sock.close()


def test_the_next_request_behind_a_discarded_body_is_not_cut_by_its_bound(srv, rt, images):
    head, body = raw_request("/v2/models/nope/infer", {"ego_states": EGO}, images)
    plan_head, plan_body = raw_request("/v1/plan", {"ego_states": EGO}, images)
    sock = uploading(srv, head)
    assert read_response(sock)[0] == 404
    sock.sendall(body + plan_head + plan_body[:100])  # the discarded body's end and the next request, together
    time.sleep(2 * srv.rt.settings.header_timeout_s)  # past the discarded body's bound: the plan is unaffected
    sock.sendall(plan_body[100:])
    status, _, payload = read_response(sock)
    assert status == 200 and len(json.loads(payload)["trajectory"]) == 12
    sock.close()


def test_a_body_that_still_arrives_after_its_answer_is_discarded_for_a_bounded_time(srv, rt):
    sock = uploading(srv, b"POST /v2/models/nope/infer HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                          b"Transfer-Encoding: chunked\r\n\r\n")
    status, _, _ = read_response(sock)
    assert status == 404
    t0 = time.monotonic()
    with pytest.raises(OSError):  # a chunk every 50 ms, without end: the server closes, the next sends fail
        while time.monotonic() - t0 < 10:
            sock.sendall(b"1\r\nx\r\n")
            time.sleep(0.05)
    assert time.monotonic() - t0 < 4 * srv.rt.settings.header_timeout_s  # linger_s: 2 header timeouts
    sock.close()


def test_many_tiny_parts_or_a_huge_part_header_are_refused_while_parsing(srv, rt, images):
    parts = multipart({"ego_states": EGO}, images) + [(f"x{i}", ("x", b"1", "image/jpeg")) for i in range(500)]
    r = post(srv, "/v1/plan", files=parts)
    assert r.status_code == 413 and "more than 32 parts" in r.json()["error"]["message"]
    big = [("request", ("r" * 4000 + ".json", json.dumps({"ego_states": EGO}).encode(), "application/json"))]
    r = post(srv, "/v1/plan", files=big + multipart({}, images)[1:])
    assert r.status_code == 413 and "bytes of headers" in r.json()["error"]["message"]


def test_png_bombs_are_refused_by_decoded_size_without_decoding(srv, rt, images):
    from test_preprocess import png_header_only

    bomb = png_header_only(8192, 8192, 16, 2)  # 402 MB to decode; its pixel data is garbage
    r = post(srv, "/v1/plan", files=multipart({"ego_states": EGO}, {k: bomb for k in images}))
    assert r.status_code == 422 and r.json()["error"]["code"] == "image_too_large"
    assert r.json()["error"]["camera"] == "front_left" and r.json()["error"]["frame"] == 0


# -- 3. corrupt images ---------------------------------------------------------------------------------------

def test_a_jpeg_with_corrupt_entropy_data_is_400_naming_camera_and_frame(srv, rt, images):
    from test_preprocess import corrupt_entropy

    bad = corrupt_entropy(sample_images(520, 296, history=1)["front_0"])
    r = post(srv, "/v1/plan", files=multipart({"ego_states": EGO}, {**images, "rear_2": bad}))
    assert r.status_code == 400, r.text
    err = r.json()["error"]
    assert (err["code"], err["camera"], err["frame"], err["field"]) == ("undecodable", "rear", 2, "rear_2")


# -- 4. streaming sessions are transactional -----------------------------------------------------------------

def test_a_refused_frame_leaves_no_trace_and_creates_no_session(srv, rt, images):
    before = len(rt.sessions)
    for i in range(57):  # vehicles whose first frame is refused after its images decoded
        r = post(srv, f"/v1/vehicles/bad-{i}/plan", files=multipart({"timestamp": 1.0, "ego_state": EGO[0],
                                                                      "timeout_ms": 1e9}, current(images)))
        assert r.status_code == 422 and r.json()["error"]["field"] == "timeout_ms"
    r = post(srv, "/v1/vehicles/bad-0/plan", files=multipart({"timestamp": 1.0, "ego_state": EGO[0]},
                                                              {**current(images), "front": b"junk"}))
    assert r.status_code == 400
    assert len(rt.sessions) == before
    for _ in range(10):
        rt.times.record(("model", 1), 2.0)
    r = post(srv, "/v1/vehicles/veh-tx/plan", files=multipart({"timestamp": 1.0, "ego_state": EGO[0]},
                                                               current(images)), headers={"X-Request-Timeout-Ms": "300"})
    assert r.status_code == 503 and r.json()["error"]["code"] == "deadline_unmeetable"
    rt.times.clear()
    assert len(rt.sessions) == before
    r = post(srv, "/v1/vehicles/veh-tx/plan", files=multipart({"timestamp": 1.0, "ego_state": EGO[0]},
                                                               current(images)))
    assert r.status_code == 200 and r.json()["history_frames"] == 1  # the honest retry: no 409
    r = post(srv, "/v1/vehicles/bad-0/plan", files=multipart({"timestamp": 1.0, "ego_state": EGO[0]},
                                                              current(images)))
    assert r.status_code == 200 and r.json()["history_frames"] == 1  # its retry is its first frame, not a 409


def test_a_retry_of_a_frame_that_timed_out_while_computing_is_planned_not_refused(srv, rt, images):
    url, req = "/v1/vehicles/veh-retry/plan", {"ego_state": EGO[0]}
    assert post(srv, url, files=multipart({**req, "timestamp": 1.0}, current(images, 0))).status_code == 200
    srv.planner.hold_at = "prefix"
    srv.planner.gate.clear()
    r = post(srv, url, files=multipart({**req, "timestamp": 1.5, "timeout_ms": 300}, current(images, 1)))
    assert r.status_code == 503 and r.json()["error"]["code"] == "deadline"
    srv.planner.reset()
    r = post(srv, url, files=multipart({**req, "timestamp": 1.5, "seed": 3}, current(images, 1)))
    assert r.status_code == 200 and r.json()["history_frames"] == 2  # replaced the unanswered frame
    assert post(srv, url, files=multipart({**req, "timestamp": 1.5}, current(images, 1))).status_code == 409
    assert post(srv, url, files=multipart({**req, "timestamp": 2.0}, current(images, 2))).json()["history_frames"] == 3


def test_frames_of_one_vehicle_enter_its_history_in_arrival_order(srv, rt, images):
    url = "/v1/vehicles/veh-order-2/plan"
    head, body = raw_request(url, {"timestamp": 1.0, "ego_state": EGO[0]}, current(images, 0))
    first = connect(srv)
    first.sendall(head + body[:-100])  # t=1.0 arrives first but its upload is slow
    wait_for(lambda: _metric(metrics(srv), "planner_inflight_bodies") >= 1)
    with ThreadPoolExecutor(1) as pool:
        second = pool.submit(post, srv, url, files=multipart({"timestamp": 1.5, "ego_state": EGO[0]},
                                                             current(images, 1)))
        time.sleep(0.3)  # t=1.5 is parsed by now, waiting for its turn
        assert not second.done()
        first.sendall(body[-100:])
        status, _, payload = read_response(first)
        assert status == 200 and json.loads(payload)["history_frames"] == 1
        r = second.result()
    assert r.status_code == 200 and r.json()["history_frames"] == 2  # not 409: t=1.0 went first
