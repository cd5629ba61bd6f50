"""The client's local parts: image encoding, the synthetic camera frames used by examples and benchmarks, and a
client that needs nothing of the server and nothing outside the base install."""

import ast
import json
import re
import subprocess
import sys
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

import cv2
import numpy as np
import pytest

from planner_service.checkpoint import load_checkpoint
from planner_service.client import PlannerClient, PlannerTimeout, encode_image, sample_ego_states, sample_images
from planner_service.config import CAMERAS, preset
from planner_service.offline import plan_offline
from planner_service.planner import Planner
from planner_service.preprocess import decode_frames
from planner_service.schemas import PlanRequest, PlanResponse


def test_an_rgb_array_is_encoded_as_a_jpeg_that_decodes_back_in_rgb_order():
    arr = np.zeros((74, 130, 3), np.uint8)
    arr[..., 0] = 200  # red
    arr[20:50, 30:90] = (10, 180, 40)
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(encode_image(arr), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.abs(back.astype(int) - arr).mean() < 3


def test_bytes_pass_through_and_paths_are_read(tmp_path):
    (tmp_path / "a.jpg").write_bytes(b"\xff\xd8xyz")
    assert encode_image(b"raw") == b"raw"
    assert encode_image(tmp_path / "a.jpg") == encode_image(str(tmp_path / "a.jpg")) == b"\xff\xd8xyz"


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.uint8), np.zeros((4, 4, 3), np.float32),
                                 np.zeros((4, 4, 4), np.uint8)])
def test_arrays_that_are_not_rgb8_are_refused(bad):
    with pytest.raises(ValueError, match="uint8"):
        encode_image(bad)


def test_sample_images_are_a_complete_history_whose_frames_move():
    cfg = preset("tiny")
    images = sample_images(130, 74)
    assert set(images) == {f"{c}_{t}" for c in CAMERAS for t in range(4)}
    mosaics = decode_frames(images, cfg)
    assert mosaics.shape == (4, cfg.view_height, cfg.mosaic_width, 3)
    assert all(np.abs(mosaics[t].astype(int) - mosaics[t + 1]).mean() > 0.1 for t in range(3))
    assert set(sample_images(130, 74, per_frame=False)) == set(CAMERAS)


def test_full_hd_sample_frames_are_camera_sized_jpegs():
    (data,) = sample_images(history=1, cameras=("front",)).values()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (1080, 1920, 3) and 150_000 <= len(data) <= 350_000


def test_sample_ego_states_are_a_valid_request():
    assert len(PlanRequest(ego_states=sample_ego_states()).ego_states) == 4


def _imported_by(module: str) -> set[str]:
    code = f"import sys, {module}; print(' '.join(sorted(sys.modules)))"
    return set(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split())


def test_the_client_imports_nothing_of_the_server():
    modules = _imported_by("planner_service.client")
    assert "planner_service.client" in modules
    assert not {m for m in modules if m == "planner_service.server" or m.startswith("planner_service.server.")}
    assert "torch" not in modules  # a light client: no model code either


def _direct_imports(module: str, seen: set[str] | None = None) -> set[str]:
    """Top-level names a package module imports (also inside functions), following its planner_service imports."""
    seen = set() if seen is None else seen
    if module in seen:
        return set()
    seen.add(module)
    root = Path(__file__).resolve().parents[1]
    path = root / (module.replace(".", "/") + ".py")
    if not path.exists():
        path = root / module.replace(".", "/") / "__init__.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
            [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else [])
        for name in names:
            if name.startswith("planner_service."):
                out |= _direct_imports(name, seen)
            else:
                out.add(name.split(".")[0])
    return out


def test_everything_the_client_imports_is_a_base_dependency():
    """What a plain `pip install planner-service` provides is enough: every third-party package the client's code
    imports (its own and the package modules it uses) is a distribution in [project] dependencies."""
    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    base = {re.split(r"[<>=!~\[ ;]", d, maxsplit=1)[0].lower().replace("_", "-") for d in project["dependencies"]}
    dists = packages_distributions()
    tops = _direct_imports("planner_service.client") - set(sys.stdlib_module_names) - {"planner_service"}
    assert {"httpx", "pydantic", "numpy", "cv2"} <= tops
    needed = {d.lower().replace("_", "-") for top in tops for d in dists.get(top, [top])}
    assert needed <= base, f"not in the base install: {sorted(needed - base)}"


def test_offline_plan_answers_the_response_model_of_an_in_memory_planner(ckpt, tmp_path):
    model, _ = load_checkpoint(ckpt, branches=("action",))
    planner = Planner(model, model.cfg)
    images = sample_images(130, 74, cameras=planner.cfg.cameras)
    r = plan_offline(planner, images, seed=3, save_to=tmp_path)
    assert isinstance(r, PlanResponse) and r.seed == 3 and r.model.name == planner.card()["name"]
    assert len(r.trajectory) == 12 and len(r.navsim_trajectory) == 8
    assert json.loads((tmp_path / "request.json").read_text())["seed"] == 3


def test_a_plan_with_a_deadline_gives_up_near_it_when_the_server_never_answers():
    import socket
    import threading
    import time


    listener = socket.create_server(("127.0.0.1", 0))  # accepts, reads, never answers: a stalled server
    held = []

    def accept():
        while True:
            try:
                conn, _ = listener.accept()
            except OSError:
                return
            held.append(conn)
            threading.Thread(target=lambda c=conn: [None for _ in iter(lambda: c.recv(65536), b"")], daemon=True).start()

    threading.Thread(target=accept, daemon=True).start()
    url = f"http://127.0.0.1:{listener.getsockname()[1]}"
    try:
        with PlannerClient(url, timeout=30.0, deadline_slack_s=0.2) as c:
            t0 = time.monotonic()
            with pytest.raises(PlannerTimeout, match="deadline"):
                c.plan(sample_images(130, 74), sample_ego_states(), timeout_ms=300)
            waited = time.monotonic() - t0
            t0 = time.monotonic()
            with pytest.raises(PlannerTimeout):
                c.plan_vehicle("car-1", sample_images(130, 74, per_frame=False), sample_ego_states()[0],
                               timestamp=1.0, timeout_ms=300)
            waited = max(waited, time.monotonic() - t0)
        assert 0.3 <= waited < 10, waited  # the deadline + slack (0.5 s), not the client's 30 s timeout
    finally:
        listener.close()
        for conn in held:
            conn.close()
