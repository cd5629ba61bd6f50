"""The contract holds on the embedded default checkpoint too: its image constraints (455x256 at least, the
formats, the byte limits) are the schema's, so schemathesis with every check finds nothing against it, as it
finds nothing against the tiny test checkpoint (tests/test_openapi.py). Fewer cases here: each positive one is a
plan of the demo preset, and only the operations that take images (the plan routes and OIP's infer): the others
do not depend on the checkpoint and are covered by the tiny one's run."""

from pathlib import Path

import httpx
import pytest
from pydantic import SecretStr

from contract_run import run_schemathesis

TOKEN = "default-contract-token"
DEFAULT = Path(__file__).resolve().parents[1] / "weights" / "demo"


def test_schemathesis_finds_no_failure_against_the_default_checkpoint(serve, tmp_path):
    pytest.importorskip("schemathesis")
    served = serve(checkpoint=DEFAULT, max_queue_size=64, api_token=SecretStr(TOKEN))
    spec = httpx.get(served.url + "/openapi.json", headers={"Authorization": f"Bearer {TOKEN}"}).json()
    form = spec["paths"]["/v1/plan"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    image = next(v for k, v in form["properties"].items() if k != "request")["x-image"]
    assert (image["min_width"], image["min_height"]) == (455, 256)  # the demo preset's, not the tiny one's
    cases, operations, _ = run_schemathesis(served.url, TOKEN, tmp_path, 8, "--phases", "fuzzing",
                                            "--include-path-regex", r"(/plan|/infer)$")
    assert operations >= 4 and cases >= 20, (cases, operations)  # /v1/plan, streaming, OIP infer (+ versioned)
    print(cases, "cases,", operations, "operations")
