"""/docs in a real browser, offline: headless Chromium (Debian's `chromium-headless-shell`, which `make test`
installs where apt can) loads the page from the live service alone, runs Swagger UI from the service's own
assets, and the rendered page lists every operation of the OpenAPI document."""

import re
import shutil
import subprocess

import httpx
import pytest
from pydantic import SecretStr

BROWSERS = ("chromium-headless-shell", "chromium")
METHODS = {"get", "put", "post", "delete", "patch", "head", "options"}


def _browser() -> str | None:
    return next((path for path in map(shutil.which, BROWSERS) if path), None)


def rendered_dom(browser: str, url: str) -> str:
    """The page's DOM after its scripts ran: a fresh profile, no network but the service (a proxy that does not
    exist for every other host), up to 20 s of virtual time for Swagger UI to fetch and render the spec."""
    run = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                          "--proxy-server=http://127.0.0.1:9", "--proxy-bypass-list=127.0.0.1",
                          "--virtual-time-budget=20000", "--dump-dom", url],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stdout


@pytest.mark.skipif(_browser() is None, reason="no Chromium here: `make test` installs chromium-headless-shell "
                    "with apt where it can (tools/install_browser.sh)")
def test_docs_render_every_operation_offline_in_a_real_browser(serve):
    served = serve(api_token=SecretStr("browser-token"), docs_public=True)
    spec = httpx.get(served.url + "/openapi.json").json()
    operations = {(method.upper(), path) for path, item in spec["paths"].items() for method in item
                  if method in METHODS}
    dom = rendered_dom(_browser(), served.url + "/docs")
    assert "SwaggerUIBundle is not defined" not in dom
    blocks = re.findall(r'<div class="opblock opblock-(\w+)[^"]*" id="([^"]+)"', dom)
    shown = set(re.findall(r'data-path="([^"]+)"', dom))
    methods = re.findall(r'opblock-summary-method">(\w+)<', dom)
    assert len(blocks) == len(operations) == len(methods), (len(blocks), sorted(operations))
    assert {path for _, path in operations} == shown
    assert sorted(m.upper() for m in methods) == sorted(m for m, _ in operations)
