"""The access log as ops read it: one logfmt line per API request with the request id, status, time, failure reason
and deadline stage (the metrics' vocabulary); none for the health probes; a value that could break a line quoted;
and a log stream that stalls costs the event loop nothing: lines beyond the queue are dropped and counted."""

import json
import logging
import re
import socket
import threading

import httpx
import pytest

from planner_service.planner import Planner
from planner_service.server.access import AccessLog, logfmt_value
from planner_service.server.app import Runtime
from planner_service.server.settings import Settings
from test_metrics import families, value
from test_server import EGO, multipart, sample_images

W, H = 130, 74
_PAIR = re.compile(r'(\w+)=("(?:[^"\\]|\\.)*"|\S+)(?: |$)')


def parse(line: str) -> dict:
    """A logfmt line -> {key: value}; the pairs must cover the whole line."""
    pairs = _PAIR.findall(line)
    assert " ".join(f"{k}={v}" for k, v in pairs) == line, line
    return {k: json.loads(v) if v.startswith('"') else v for k, v in pairs}


def access_lines(caplog, served) -> list[dict]:
    served.rt.access.flush()
    return [parse(r.getMessage()) for r in caplog.records if r.name == "planner_service.access"]


@pytest.fixture
def caplog_access(caplog):
    caplog.set_level(logging.INFO, logger="planner_service.access")
    return caplog


def test_values_that_could_break_a_line_are_json_strings():
    assert logfmt_value("/v1/plan") == "/v1/plan" and logfmt_value(200) == "200" and logfmt_value(12.345) == "12.3"
    for raw in ('a b', 'x"y', 'k=v', 'back\\slash', 'new\nline', 'caf\u00e9', ''):
        quoted = logfmt_value(raw)
        assert quoted.startswith('"') and json.loads(quoted) == raw and "\n" not in quoted and quoted.isascii()


def test_every_request_gets_one_line_with_its_id_status_time_and_reason(served, caplog_access):
    images = sample_images(W, H)
    trace = "4bf92f3577b34da6a3ce929d0e0e4736"
    ok = httpx.post(served.url + "/v1/plan", timeout=60,
                    headers={"X-Request-ID": "acc-ok", "traceparent": f"00-{trace}-00f067aa0ba902b7-01"},
                    files=multipart({"ego_states": EGO, "seed": 3}, images))
    bad = httpx.post(served.url + "/v1/plan", timeout=60,  # an all-zero trace id is invalid: no trace_id
                     headers={"X-Request-ID": "acc-bad", "traceparent": f"00-{'0' * 32}-00f067aa0ba902b7-01"},
                     files=multipart({"ego_states": EGO[:1]}, images))
    gone = httpx.get(served.url + "/v1/nowhere", headers={"X-Request-ID": "acc-404"})
    late = httpx.post(served.url + "/v1/plan", timeout=60,
                      headers={"X-Request-ID": "acc-late", "X-Request-Timeout-Ms": "0.001"},
                      files=multipart({"ego_states": EGO}, images))
    for probe in ("/v2/health/live", "/v2/health/ready"):
        assert httpx.get(served.url + probe).status_code == 200
    assert (ok.status_code, bad.status_code, gone.status_code, late.status_code) == (200, 422, 404, 503)

    lines = access_lines(caplog_access, served)
    by_id = {}
    for line in lines:
        by_id.setdefault(line.get("request_id"), []).append(line)
    assert all(len(by_id[rid]) == 1 for rid in ("acc-ok", "acc-bad", "acc-404", "acc-late")), lines
    assert not [line for line in lines if line["path"].startswith("/v2/health")]  # probes: never logged

    line = by_id["acc-ok"][0]
    assert (line["method"], line["path"], line["status"], line["trace_id"]) == ("POST", "/v1/plan", "200", trace)
    assert list(line)[:2] == ["request_id", "trace_id"] and "trace_id" not in by_id["acc-bad"][0]
    assert "reason" not in line and "stage" not in line and re.match(r"^127\.0\.0\.1:\d+$", line["client"])
    assert float(line["ms"]) >= ok.json()["timing_ms"]["vis_enc"] + ok.json()["timing_ms"]["core_gen"]
    assert (by_id["acc-bad"][0]["status"], by_id["acc-bad"][0]["reason"]) == ("422", "invalid_input")
    assert (by_id["acc-404"][0]["path"], by_id["acc-404"][0]["reason"]) == ("/v1/nowhere", "not_found")
    late_line, code = by_id["acc-late"][0], late.json()["error"]["code"]
    assert late_line["status"] == "503" and late_line["reason"] in ("admission", "deadline"), (late_line, code)
    assert late_line["stage"] in ("admission", "upload", "decode"), late_line


def test_a_raw_path_with_quotes_and_equals_signs_stays_one_parsable_line(served, caplog_access):
    with socket.create_connection(("127.0.0.1", served.port), timeout=10) as sock:
        sock.sendall(b'GET /v1/x"y=z\\w HTTP/1.1\r\nHost: t\r\nX-Request-ID: acc-raw\r\nConnection: close\r\n\r\n')
        reply = b""
        while chunk := sock.recv(65536):
            reply += chunk
    assert reply.startswith(b"HTTP/1.1 404"), reply[:100]
    [line] = [x for x in access_lines(caplog_access, served) if x.get("request_id") == "acc-raw"]
    assert line["path"] == '/v1/x"y=z\\w' and line["status"] == "404"


def test_a_stalled_log_stream_never_blocks_the_caller_lines_beyond_the_queue_are_dropped_and_counted(caplog):
    caplog.set_level(logging.INFO, logger="planner_service.access")
    entered, release, written = threading.Event(), threading.Event(), []

    class StalledStream(logging.Handler):  # a log pipe whose reader stopped reading
        def emit(self, record):
            entered.set()
            release.wait()
            written.append(record.getMessage())

    class Dropped:
        count = 0

        def inc(self):
            self.count += 1

    handler, dropped = StalledStream(), Dropped()
    logger = logging.getLogger("planner_service.access")
    logger.addHandler(handler)
    access = AccessLog(max_lines=8, dropped=dropped)
    try:
        access.record(n=0)
        assert entered.wait(10)  # the writer holds line 0 inside the stalled handler
        caller = threading.Thread(target=lambda: [access.record(n=i) for i in range(1, 12)])
        caller.start()
        caller.join(10)
        assert not caller.is_alive(), "record() waited for the stalled stream"
        assert dropped.count == 3  # 8 lines queued behind the stalled one, 3 more had no room
        release.set()
        access.flush()
        assert written == [f"n={i}" for i in range(9)]  # in order, the dropped ones missing
    finally:
        release.set()
        access.close()
        logger.removeHandler(handler)


def test_the_dropped_lines_are_exported_and_the_setting_turns_the_log_off(served, ckpt, caplog_access):
    fams = families(served)
    assert value(fams, "planner_access_log_dropped", "planner_access_log_dropped_total") == 0
    rt = Runtime(Settings(checkpoint=ckpt, access_log=False))
    try:
        rt.access.record(request_id="off")
        rt.access.flush()
        assert not [r for r in caplog_access.records if r.name == "planner_service.access" and "off" in r.getMessage()]
    finally:
        rt.shutdown()


class FailingPlanner:
    """The real planner, failing its plans once `fail` is set (a fault inside the model code)."""

    def __init__(self, planner):
        self.planner, self.fail = planner, False

    def __getattr__(self, name):
        return getattr(self.planner, name)

    def plan(self, *args, **kw):
        if self.fail:
            raise RuntimeError("the model failed")
        return self.planner.plan(*args, **kw)


def test_a_plan_that_fails_is_500_internal_and_its_request_id_is_in_the_error_log_and_the_access_line(
        serve, ckpt, caplog_access):

    planner = FailingPlanner(Planner.from_checkpoint(ckpt))
    srv = serve(planner_factory=lambda: planner)
    planner.fail = True
    r = httpx.post(srv.url + "/v1/plan", timeout=60, headers={"X-Request-ID": "acc-fault"},
                   files=multipart({"ego_states": EGO}, sample_images(W, H)))
    assert r.status_code == 500 and r.json()["error"]["code"] == "internal"
    assert "Traceback" not in r.text and "the model failed" not in r.text  # never a stack trace to the client
    [line] = [x for x in access_lines(caplog_access, srv) if x.get("request_id") == "acc-fault"]
    assert (line["status"], line["reason"]) == ("500", "internal")
    errors = [rec for rec in caplog_access.records if rec.levelno >= logging.ERROR and "acc-fault" in rec.getMessage()]
    assert {rec.name for rec in errors} == {"planner_service.server.worker", "planner_service.server.errors"}, errors
