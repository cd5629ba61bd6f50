"""The OpenAPI document is the contract: /docs and /redoc behind the API's token (or public when the operator says
so), each route's real answers and headers, the bearer scheme, the image parts by name, and schemathesis run
against the live service with every check finding nothing."""

import json
import re
from pathlib import Path

import httpx
import pytest
from pydantic import SecretStr

from contract_run import run_schemathesis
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


def test_docs_pages_load_their_assets_from_the_server_never_a_cdn(served):
    """Air-gapped /docs and /redoc: every script, stylesheet and icon they name is a path of this server, served
    200 (behind the same token as the pages); nothing else is served from the assets path."""
    for page, wanted in (("/docs", {"swagger-ui-bundle.js", "swagger-ui.css", "favicon.png"}),
                         ("/redoc", {"redoc.standalone.js", "favicon.png"})):
        html = httpx.get(served.url + page, headers=AUTH).text
        assert not re.search(r"(https?:)?//", html.replace("http-equiv", "")), page  # no URL with a host
        refs = set(re.findall(r'(?:src|href)=["\']?([^"\' >]+)', html)) | set(re.findall(r"url: '([^']+)'", html))
        assets = {r for r in refs if r.startswith("/docs/assets/")}
        assert {a.rsplit("/", 1)[1] for a in assets} == wanted, (page, refs)
        for asset in assets:
            assert httpx.get(served.url + asset).status_code == 401, asset
            r = httpx.get(served.url + asset, headers=AUTH)
            assert r.status_code == 200 and len(r.content) > 1000, asset
    js = httpx.get(served.url + "/docs/assets/swagger-ui-bundle.js", headers=AUTH)
    assert js.headers["content-type"].startswith("text/javascript") and b"SwaggerUIBundle" in js.content
    assert httpx.get(served.url + "/docs/assets/..%2Fcore.py", headers=AUTH).status_code == 404
    assert httpx.get(served.url + "/docs/assets/index.html", headers=AUTH).status_code == 404


def test_image_constraints_of_the_served_checkpoint_are_in_the_schema(served, spec):
    """Minimum size (the served checkpoint's resize size), formats, byte limits: in each image's schema, as
    `x-image` for tools and in its description; multipart parts declare JPEG/PNG and at least one byte."""
    cfg, st = served.rt.planner.cfg, served.rt.settings
    want = {"formats": ["image/jpeg", "image/png"], "min_width": cfg.resize_width, "min_height": cfg.resize_height,
            "max_pixels": 8192 * 8192, "max_decoded_bytes": st.max_image_decoded_bytes,
            "max_request_decoded_bytes": st.max_request_decoded_bytes, "max_body_bytes": st.max_body_bytes}
    size = f"at least {cfg.resize_width}x{cfg.resize_height} pixels"
    for path in ("/v1/plan", "/v1/vehicles/{vehicle_id}/plan"):
        body = spec["paths"][path]["post"]["requestBody"]
        assert str(st.max_body_bytes) in body["description"], path
        form = body["content"]["multipart/form-data"]
        parts = {k: v for k, v in form["schema"]["properties"].items() if k != "request"}
        for key, part in parts.items():
            assert part["x-image"] == want and part["minLength"] == 1 and part["format"] == "binary", key
            assert size in part["description"] and "PNG" in part["description"], key
            assert form["encoding"][key] == {"contentType": "image/jpeg, image/png"}, key
    models = spec["components"]["schemas"]
    infer_images = models["InferRequest"]["properties"]["inputs"]["prefixItems"][0]["properties"]["data"]["items"]
    for image in (*models["PlanRequestJSON"]["properties"]["images"]["properties"].values(),
                  *models["VehicleFrameJSON"]["properties"]["images"]["properties"].values(), infer_images):
        assert image["x-image"] == want and image["contentEncoding"] == "base64" and image["minLength"] >= 4
        assert size in image["description"]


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
                                                                  "/v1/imagine", "/v2/models/{name}/infer",
                                                                  "/v2/models/{name}/versions/{version}/infer")), path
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
    cases, operations, total = run_schemathesis(served.url, TOKEN, tmp_path, 25)
    assert cases > 500 and operations == total, (cases, operations, total)
    print(cases, "cases,", operations, "operations")
