"""The health listener: the probes and /metrics on a port of their own, so that a connection flood of the API port
(its `max_connections` cap counts every connection, and past it uvicorn answers every request 503) cannot fail
the orchestrator's probes or the scrape. The routes stay on the API port too; the health listener serves nothing
else, /metrics there takes the API's token, and it stops with the API server."""

import http.client
import json
import socket
import time
from urllib.parse import urlsplit

import pytest
from pydantic import SecretStr

FLOOD = 300  # half-sent request heads, over the default max_connections (256)
PROBE_BOUND_S = 0.1  # what a probe may take under the flood
TOKEN = "probe-secret"


def get(url: str, path: str, headers: dict | None = None) -> tuple[int, bytes, float]:
    """(status, body, seconds) of one GET on a new connection, as a kubelet probe makes it."""
    where = urlsplit(url)
    t0 = time.perf_counter()
    conn = http.client.HTTPConnection(where.hostname, where.port, timeout=10)
    try:
        conn.request("GET", path, headers=headers or {})
        r = conn.getresponse()
        body = r.read()
    finally:
        conn.close()
    return r.status, body, time.perf_counter() - t0


def wait_for(pred, timeout=20):
    end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < end, "condition not reached"
        time.sleep(0.05)


@pytest.fixture(scope="module")
def srv(serve):
    # The default cap; heads may take 60 s, so the flood holds its connections for the whole test.
    return serve(health=True, max_connections=256, header_timeout_s=60, api_token=SecretStr(TOKEN))


@pytest.fixture()
def flood(srv):
    socks = []
    try:
        for _ in range(FLOOD):
            sock = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
            sock.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\n")  # a request head that never ends
            socks.append(sock)
        yield socks
    finally:
        for sock in socks:
            sock.close()


def test_probes_and_metrics_on_the_health_listener_answer_fast_while_the_api_port_is_flooded(srv, flood):
    # The flood holds the API port's cap: there even the probes get uvicorn's 503.
    wait_for(lambda: get(srv.url, "/v2/health/live")[0] == 503)
    auth = {"Authorization": f"Bearer {TOKEN}"}
    took = []
    for _ in range(10):
        for path in ("/v2/health/live", "/v2/health/ready"):
            status, body, seconds = get(srv.health_url, path)
            assert status == 200, (path, body)
            took.append(seconds)
        status, body, seconds = get(srv.health_url, "/metrics", auth)
        assert status == 200 and b"planner_ready 1.0" in body
    assert max(took) < PROBE_BOUND_S, sorted(took)[-5:]
    assert json.loads(get(srv.health_url, "/v2/health/ready")[1]) == {"ready": True, "status": "ready"}


def test_the_health_listener_serves_the_probes_and_metrics_only_and_metrics_keep_the_token(srv):
    assert get(srv.health_url, "/v2/health/live")[0] == 200
    assert get(srv.health_url, "/metrics")[0] == 401  # as on the API port
    assert get(srv.health_url, "/metrics", {"Authorization": f"Bearer {TOKEN}"})[0] == 200
    for path in ("/v1/model", "/v2", "/openapi.json"):
        assert get(srv.health_url, path, {"Authorization": f"Bearer {TOKEN}"})[0] == 404
    for path in ("/v2/health/live", "/v2/health/ready"):  # still on the API port too
        assert get(srv.url, path)[0] == 200


def test_draining_shows_on_the_health_listener_and_it_stops_with_the_api_server(serve):
    s = serve(health=True)
    s.rt.begin_drain()
    assert get(s.health_url, "/v2/health/ready")[:2] == (503, b'{"ready":false,"status":"draining"}')
    assert get(s.health_url, "/v2/health/live")[0] == 200
    s.stop()
    assert not s.thread.is_alive()
    with pytest.raises(ConnectionRefusedError):
        get(s.health_url, "/v2/health/live")
