"""The OpenAPI document is the contract: /docs and /redoc behind the API's token (or public when the operator says
so), each route's real answers and headers, the bearer scheme, the image parts by name, and schemathesis run
against the live service with every check finding nothing."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from pydantic import SecretStr

from planner_service.config import CAMERAS

TOKEN = "contract-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
TESTS = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def served(serve):
    return serve(max_queue_size=64, api_token=SecretStr(TOKEN))


@pytest.fixture(scope="module")
def spec(served):
    return httpx.get(served.url + "/openapi.json", headers=AUTH).json()


def test_docs_and_redoc_are_served_behind_the_token_unless_the_operator_opens_them(served):
    for path in ("/docs", "/redoc", "/openapi.json"):
        assert httpx.get(served.url + path).status_code == 401, path
        r = httpx.get(served.url + path, headers=AUTH)
        assert r.status_code == 200, path
    assert "swagger-ui" in httpx.get(served.url + "/docs", headers=AUTH).text
    assert "redoc" in httpx.get(served.url + "/redoc", headers=AUTH).text.lower()
    settings = served.rt.settings
    try:
        settings.docs_public = True
        for path in ("/docs", "/redoc", "/openapi.json"):
            assert httpx.get(served.url + path).status_code == 200, path
        assert httpx.get(served.url + "/v1/model").status_code == 401  # the API stays behind its token
    finally:
        settings.docs_public = False


def _responses(spec, path, method):
    return set(spec["paths"][path][method]["responses"])


def test_each_route_documents_its_real_answers(spec):
    assert _responses(spec, "/v1/plan", "post") == {"200", "400", "401", "413", "415", "422", "503"}
    assert _responses(spec, "/v1/vehicles/{vehicle_id}/plan", "post") == {
        "200", "400", "401", "409", "413", "415", "422", "503"}
    assert _responses(spec, "/v1/vehicles/{vehicle_id}", "delete") == {"204", "400", "401", "404", "422"}
    assert "404" in _responses(spec, "/v2/models/{name}", "get")
    assert "404" in _responses(spec, "/v2/models/{name}/ready", "get")
    assert "404" in _responses(spec, "/v2/models/{name}/infer", "post")
    assert "404" not in _responses(spec, "/v1/plan", "post")
    metrics = spec["paths"]["/metrics"]["get"]["responses"]["200"]["content"]
    assert set(metrics) == {"text/plain"} and metrics["text/plain"]["schema"] == {"type": "string"}
    for path, method, model in (("/v1/model", "get", "ModelCard"), ("/v2", "get", "ServerMetadata"),
                                ("/v2/models/{name}", "get", "ModelMetadata"),
                                ("/v2/models/{name}/ready", "get", "ModelReady"),
                                ("/v2/health/live", "get", "Live"), ("/v2/health/ready", "get", "Ready"),
                                ("/v2/models/{name}/infer", "post", "InferResponse")):
        ok = spec["paths"][path][method]["responses"]["200"]["content"]["application/json"]["schema"]
        assert ok == {"$ref": f"#/components/schemas/{model}"}, path
    oip_error = spec["paths"]["/v2/models/{name}"]["get"]["responses"]["404"]["content"]["application/json"]
    assert oip_error["schema"]["$ref"].endswith("/OIPError")
    assert "HTTPValidationError" not in json.dumps(spec)


def test_bearer_scheme_and_the_headers_are_documented(spec):
    assert spec["components"]["securitySchemes"]["bearer"] == {
        "type": "http", "scheme": "bearer", "description": "`Authorization: Bearer <token>` (RFC 6750)"}
    for path, ops in spec["paths"].items():
        for op in ops.values():
            probe = path.startswith("/v2/health/")
            assert op["security"] == ([] if probe else [{"bearer": []}]), path
            names = {p["name"] for p in op.get("parameters", []) if p["in"] == "header"}
            assert ("X-Request-ID" in names) != probe, path
            assert ("X-Request-Timeout-Ms" in names) == (path in ("/v1/plan", "/v1/vehicles/{vehicle_id}/plan",
                                                                  "/v2/models/{name}/infer")), path
            if not probe:
                for answer in op["responses"].values():
                    assert "X-Request-ID" in answer["headers"], path
    assert "Retry-After" in spec["paths"]["/v1/plan"]["post"]["responses"]["503"]["headers"]


def test_image_parts_are_named_properties_and_ego_states_has_its_length(spec):
    body = spec["paths"]["/v1/plan"]["post"]["requestBody"]["content"]
    form = body["multipart/form-data"]["schema"]
    keys = [f"{c}_{t}" for c in CAMERAS for t in range(4)]
    assert form["required"] == ["request", *keys] and form["additionalProperties"] is False
    assert all(form["properties"][k]["format"] == "binary" for k in keys)
    assert form["properties"]["request"]["properties"]["ego_states"]["minItems"] == 4
    assert form["properties"]["request"]["properties"]["ego_states"]["maxItems"] == 4
    assert body["multipart/form-data"]["encoding"]["request"] == {"contentType": "application/json"}
    json_images = spec["components"]["schemas"]["PlanRequestJSON"]["properties"]["images"]
    assert json_images["required"] == keys and json_images["additionalProperties"] is False
    stream = spec["paths"]["/v1/vehicles/{vehicle_id}/plan"]["post"]["requestBody"]["content"]
    assert stream["multipart/form-data"]["schema"]["required"] == ["request", *CAMERAS]
    infer = spec["components"]["schemas"]["InferRequest"]["properties"]["inputs"]["prefixItems"]
    assert [t["properties"]["name"]["const"] for t in infer] == ["images", "ego_states", "seed"]
    assert infer[0]["properties"]["shape"]["const"] == [24] and infer[1]["properties"]["shape"]["const"] == [4, 8]


@pytest.mark.slow
def test_schemathesis_finds_no_failure_of_any_check(served, tmp_path):
    """`schemathesis run` with every check (status codes, content types, headers, response schemas, positive and
    negative data, auth, methods, stateful links) against the live service: every operation tested, every case
    answered (no transport error: a refusal before the body is read still reaches the client) and no failure."""
    pytest.importorskip("schemathesis")
    env = {**os.environ, "SCHEMATHESIS_HOOKS": "schemathesis_hooks",
           "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "schemathesis.cli", "--config-file", str(TESTS / "schemathesis.toml"), "run",
           served.url + "/openapi.json", "-H", f"Authorization: Bearer {TOKEN}", "--max-examples", "25",
           "--no-color", "--seed", "1"]
    run = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    tail = run.stdout[-4000:]
    assert run.returncode == 0 and "No issues found" in run.stdout, tail
    operations = re.search(r"Selected: (\d+)/(\d+)\s+Tested: (\d+)", run.stdout)
    assert operations and operations.group(1) == operations.group(2) == operations.group(3), tail
    cases = re.search(r"(\d+) generated, (\d+) passed(, \d+ errored)?", run.stdout)
    assert cases and int(cases.group(1)) > 500 and cases.group(1) == cases.group(2) and not cases.group(3), tail
    print(cases.group(0), operations.group(0).split()[-1], "operations")
