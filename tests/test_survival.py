"""The service process survives every input a decoder was once crashed or bloated by, and plans right after.

The server runs as its own process (`planner-service serve`), so a decoder fault shows as a dead process here,
not as a dead test run: each hostile image goes into a camera part of /v1/plan and of a streaming request, is
answered with a 4xx naming the camera and frame, and the same process then answers a valid plan with 200."""

import os
import socket
import subprocess
import sys
import time

import httpx
import pytest

from fuzz import forge_jpeg as fj
from planner_service.client import PlannerClient, PlannerError, sample_ego_states, sample_images
from planner_service.config import CAMERAS
from test_image_whitelist import flat_rows, png_file


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(ckpt):
    port = free_port()
    env = {**os.environ, "PLANNER_WARMUP_ITERS": "1", "PLANNER_DEFAULT_TIMEOUT_MS": "10000",
           "PLANNER_ACCESS_LOG": "false"}
    proc = subprocess.Popen([sys.executable, "-m", "planner_service.cli", "serve", "--checkpoint", str(ckpt),
                             "--port", str(port), "--health-port", "off", "--log-level", "warning"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while True:
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, "the server did not become ready"
        try:
            if httpx.get(url + "/v2/health/ready", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    yield proc, url
    proc.terminate()
    proc.wait(60)


HOSTILE = {
    # An RGB lossless file (no JFIF, Adobe transform 0) killed the process (SIGSEGV) in libjpeg's scaled decode.
    "lossless 1920x1080": lambda: fj.jpeg(1920, 1080, mode="lossless", jfif_app=False, adobe_transform=0),
    "multi-scan 8192x8192": lambda: fj.jpeg(8192, 8192, mode="multiscan"),  # ~400 MB of coefficients
    "arithmetic": lambda: fj.jpeg(1920, 1080, mode="arithmetic"),
    "1.9 M COM segments": lambda: fj.many_comments(1920, 1080),
    "PNG with 1 GB of extra zeros": lambda: png_file(1920, 1080, flat_rows(1920, 1080, extra_zeros=1 << 30)),
}


@pytest.mark.parametrize("name", list(HOSTILE))
def test_a_hostile_image_is_refused_and_the_same_process_plans_right_after(server, name):
    proc, url = server
    images = sample_images(130, 74)
    images["rear_2"] = HOSTILE[name]()
    with PlannerClient(url, timeout=60) as client:
        with pytest.raises(PlannerError) as e:
            client.plan(images, sample_ego_states())
        assert 400 <= e.value.status < 500, e.value
        assert e.value.detail.get("camera") == "rear" and e.value.detail.get("frame") == 2, e.value.detail
        current = {c: images[f"{c}_3"] for c in CAMERAS}
        current["front"] = HOSTILE[name]()
        with pytest.raises(PlannerError) as e:
            client.plan_vehicle("survivor", current, sample_ego_states()[-1], timestamp=time.time())
        assert 400 <= e.value.status < 500 and e.value.detail.get("camera") == "front", e.value.detail
        assert proc.poll() is None
        plan = client.plan(sample_images(130, 74), sample_ego_states())
        assert len(plan.trajectory) == 12
