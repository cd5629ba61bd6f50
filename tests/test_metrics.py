"""/metrics as an ops engineer reads it: parsed with prometheus_client's own parser, every series with its type
and label set, requests by route template and method, failure reasons that keep status codes apart, the process
and platform collectors and the build info."""

import platform

import httpx
from prometheus_client.parser import text_string_to_metric_families

from planner_service import __version__
from planner_service.server.metrics import FAILURE_REASONS
from test_server import EGO, multipart, sample_images

W, H = 130, 74

# name -> (type, label names) of every planner_* family the service exports on CPU
FAMILIES = {
    "planner_build_info": ("gauge", {"version", "python", "torch"}),
    "planner_requests": ("counter", {"handler", "method", "code"}),
    "planner_request_failures": ("counter", {"reason"}),
    "planner_deadline_exceeded": ("counter", {"stage"}),
    "planner_plans_aborted": ("counter", {"stage"}),
    "planner_admission_measurements": ("counter", set()),
    "planner_request_duration_seconds": ("histogram", {"handler", "method"}),
    "planner_queue_duration_seconds": ("histogram", set()),
    "planner_decode_duration_seconds": ("histogram", set()),
    "planner_stage_duration_seconds": ("histogram", {"stage"}),
    "planner_batch_size": ("histogram", set()),
    "planner_ready": ("gauge", set()),
    "planner_inflight_requests": ("gauge", set()),
    "planner_queue_size": ("gauge", set()),
    "planner_active_sessions": ("gauge", set()),
    "planner_inflight_bodies": ("gauge", set()),
    "planner_inflight_body_bytes": ("gauge", set()),
    "planner_decode_pending_images": ("gauge", set()),
    "planner_service_time_estimate_seconds": ("gauge", {"part"}),
    "planner_model_info": ("gauge", {"name", "version", "sha256", "trained"}),
    "planner_access_log_dropped": ("counter", set()),
}


def families(served) -> dict:
    r = httpx.get(served.url + "/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain; version=0.0.4")
    return {f.name: f for f in text_string_to_metric_families(r.text)}


def value(fams, family: str, sample: str, **labels) -> float:
    return sum(s.value for s in fams[family].samples if s.name == sample and labels.items() <= s.labels.items())


def test_every_series_parses_with_its_type_and_label_set(served):
    fams = families(served)
    planner = {n for n in fams if n.startswith("planner_")}
    assert planner == set(FAMILIES)  # nothing undocumented, nothing missing (the CUDA gauges are CUDA-only)
    for name, (kind, labels) in FAMILIES.items():
        fam = fams[name]
        assert fam.type == kind, name
        assert fam.documentation, name
        for s in fam.samples:
            assert set(s.labels) - {"le"} == labels, (name, s.labels)
    for name in ("process_resident_memory_bytes", "process_cpu_seconds", "process_open_fds", "python_info",
                 "python_gc_collections"):
        assert name in fams, name
    (build,) = fams["planner_build_info"].samples
    assert build.value == 1 and build.labels["version"] == __version__
    assert build.labels["python"] == platform.python_version()
    assert {s.labels["reason"] for s in fams["planner_request_failures"].samples} == set(FAILURE_REASONS)


def test_requests_are_counted_and_timed_by_route_template_and_method_never_the_raw_path(served):
    images = sample_images(W, H)
    httpx.post(served.url + "/v1/vehicles/car-77/plan", timeout=30,
               files=multipart({"timestamp": 1.0, "ego_state": EGO[-1], "seed": 1},
                               {k.removesuffix("_3"): v for k, v in images.items() if k.endswith("_3")}))
    assert httpx.delete(served.url + "/v1/vehicles/car-77").status_code == 204
    assert httpx.delete(served.url + "/v1/vehicles/car-77").status_code == 404
    assert httpx.get(served.url + "/v1/no/such/route").status_code == 404
    assert httpx.put(served.url + "/v1/model").status_code == 405
    fams = families(served)
    text = httpx.get(served.url + "/metrics").text
    assert "car-77" not in text
    stream = "/v1/vehicles/{vehicle_id}/plan"
    assert value(fams, "planner_requests", "planner_requests_total", handler=stream, method="POST", code="200") == 1
    assert value(fams, "planner_request_duration_seconds", "planner_request_duration_seconds_count",
                 handler=stream, method="POST") == 1
    session = "/v1/vehicles/{vehicle_id}"
    for code in ("204", "404"):
        assert value(fams, "planner_requests", "planner_requests_total", handler=session, method="DELETE",
                     code=code) == 1
    assert value(fams, "planner_requests", "planner_requests_total", handler="unmatched", code="404") == 1
    assert value(fams, "planner_requests", "planner_requests_total", handler="/v1/model", method="PUT",
                 code="405") == 1
    # /metrics scrapes count under their own handler, apart from the plans
    assert value(fams, "planner_requests", "planner_requests_total", handler="/metrics", method="GET") >= 1
    assert value(fams, "planner_request_duration_seconds", "planner_request_duration_seconds_count",
                 handler="/v1/plan") == 0


def test_failure_reasons_keep_the_status_codes_apart(served):
    before = families(served)
    images = sample_images(W, H)
    cases = [
        (400, "malformed_request", dict(content=b"{", headers={"content-type": "application/json"})),
        (413, "payload_too_large", dict(content=b"x" * (served.rt.settings.max_body_bytes + 1),
                                        headers={"content-type": "application/json"})),
        (415, "unsupported_media_type", dict(content=b"x", headers={"content-type": "text/plain"})),
        (422, "invalid_input", dict(files=multipart({"ego_states": EGO[:1]}, images))),
    ]
    for status, _, kw in cases:
        assert httpx.post(served.url + "/v1/plan", timeout=30, **kw).status_code == status
    frame = {k.removesuffix("_3"): v for k, v in images.items() if k.endswith("_3")}
    for _ in range(2):  # the same timestamp twice: 409
        r = httpx.post(served.url + "/v1/vehicles/car-9/plan", timeout=30,
                       files=multipart({"timestamp": 5.0, "ego_state": EGO[-1]}, frame))
    assert r.status_code == 409
    cases.append((409, "out_of_order", None))
    after = families(served)
    for status, reason, _ in cases:
        got = value(after, "planner_request_failures", "planner_request_failures_total", reason=reason)
        assert got == value(before, "planner_request_failures", "planner_request_failures_total", reason=reason) + 1, \
            (status, reason)


def test_the_readme_lists_every_series(served):
    from pathlib import Path

    readme = (Path(__file__).resolve().parent.parent / "docs" / "operations.md").read_text()
    section = readme[readme.index("## Metrics (`GET /metrics`)"):readme.index("## Alerts")]
    for fam in families(served).values():
        names = {fam.name, *(s.name for s in fam.samples if not s.name.endswith(("_bucket", "_count", "_sum")))}
        assert any(f"`{n}`" in section for n in names), fam.name
    assert "histogram_quantile(0.99" in section and 'code=~"[45].."' in section  # the two example queries
