"""Open Inference Protocol inference (`POST /v2/models/{name}/infer`) as KServe and Triton clients call it:
tritonclient's InferInput/infer (binary tensor extension) and plain JSON, the /v1/plan planner's trajectory for
the same seed, the same refusals with the protocol's error body."""

import base64
import json

import httpx
import numpy as np
import pytest

from planner_service.client import PlannerClient, sample_ego_states, sample_images
from planner_service.config import CAMERAS
from planner_service.schemas import EgoState

http = pytest.importorskip("tritonclient.http")

W, H = 130, 74
EGO = sample_ego_states()


@pytest.fixture(scope="module")
def images():
    return sample_images(W, H)


def ordered(images) -> list[bytes]:
    """The `images` tensor: camera-major, then frame, oldest first."""
    return [images[f"{c}_{t}"] for c in CAMERAS for t in range(4)]


def ego_matrix() -> np.ndarray:
    return np.asarray([EgoState.model_validate(s).vector() for s in EGO], np.float32)  # (4, 8)


def triton_inputs(images, seed=None, ego=None):
    tensors = [("images", np.asarray(ordered(images), dtype=np.object_), "BYTES"),
               ("ego_states", ego_matrix() if ego is None else ego, "FP32")]
    if seed is not None:
        tensors.append(("seed", np.asarray([seed], np.int64), "INT64"))
    out = []
    for name, value, datatype in tensors:
        t = http.InferInput(name, list(value.shape), datatype)
        t.set_data_from_numpy(value)
        out.append(t)
    return out


def reference(served, images, seed):
    with PlannerClient(served.url) as c:
        r = c.plan(images, EGO, seed=seed)
    return np.array([[p.x, p.y, p.heading] for p in r.trajectory], np.float32)


def test_tritonclient_infer_gives_the_v1_plan_trajectory_for_the_same_seed(served, images):
    name = served.rt.model_info["name"]
    client = http.InferenceServerClient(served.url.removeprefix("http://"))
    try:
        meta = client.get_model_metadata(name)
        assert [(i["name"], i["datatype"], i["shape"]) for i in meta["inputs"]] == [
            ("images", "BYTES", [24]), ("ego_states", "FP32", [4, 8]), ("seed", "INT64", [1])]
        assert [(o["name"], o["shape"]) for o in meta["outputs"]] == [
            ("trajectory", [12, 3]), ("navsim_trajectory", [8, 3]), ("seed", [1]), ("attention", [2, 14])]
        result = client.infer(name, triton_inputs(images, seed=7))
        trajectory = result.as_numpy("trajectory")
        assert trajectory.dtype == np.float32 and trajectory.shape == (12, 3)
        np.testing.assert_array_equal(trajectory, reference(served, images, 7))
        np.testing.assert_array_equal(result.as_numpy("navsim_trajectory"), trajectory[:8])
        assert result.as_numpy("seed").tolist() == [7]
        response = result.get_response()
        assert response["model_name"] == name and response["parameters"]["total_ms"] > 0
        # JSON outputs when asked per output
        outputs = [http.InferRequestedOutput("trajectory", binary_data=False), http.InferRequestedOutput("seed")]
        result = client.infer(name, triton_inputs(images, seed=7), outputs=outputs)
        np.testing.assert_array_equal(result.as_numpy("trajectory"), trajectory)
        assert result.as_numpy("navsim_trajectory") is None
        # no seed: one is drawn and returned, and replays
        drawn = client.infer(name, triton_inputs(images))
        seed = int(drawn.as_numpy("seed")[0])
        np.testing.assert_array_equal(drawn.as_numpy("trajectory"), reference(served, images, seed))
    finally:
        client.close()


def test_json_body_with_base64_images_and_the_raw_ego_fields_plans_the_same(served, images):
    name = served.rt.model_info["name"]
    history = [{"name": "images", "datatype": "BYTES", "shape": [24],
                "data": [base64.b64encode(b).decode() for b in ordered(images)]},
               {"name": "seed", "datatype": "INT64", "shape": [1], "data": [3]}]
    raw = [{"name": "command", "datatype": "BYTES", "shape": [4], "data": [s["command"] for s in EGO]},
           {"name": "velocity", "datatype": "FP32", "shape": [4, 2], "data": [s["velocity"] for s in EGO]},
           {"name": "acceleration", "datatype": "FP32", "shape": [4, 2], "data": [s["acceleration"] for s in EGO]}]
    r = httpx.post(f"{served.url}/v2/models/{name}/infer", json={"id": "req-1", "inputs": history + raw}, timeout=30)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["id"] == "req-1" and body["model_version"] == served.rt.model_info["version"]
    out = {o["name"]: o for o in body["outputs"]}
    assert out["trajectory"]["shape"] == [12, 3] and out["trajectory"]["datatype"] == "FP32"
    got = np.asarray(out["trajectory"]["data"], np.float32).reshape(12, 3)
    np.testing.assert_array_equal(got, reference(served, images, 3))
    flat = [{"name": "ego_states", "datatype": "FP32", "shape": [4, 8], "data": ego_matrix().reshape(-1).tolist()}]
    r = httpx.post(f"{served.url}/v2/models/{name}/infer", json={"inputs": history + flat}, timeout=30)
    np.testing.assert_array_equal(np.asarray(r.json()["outputs"][0]["data"], np.float32).reshape(12, 3), got)


@pytest.mark.parametrize("edit, status, says", [
    (lambda b: b["inputs"].pop(0), 422, "'images' is missing"),
    (lambda b: b["inputs"][0].update(shape=[23], data=b["inputs"][0]["data"][:23]), 422, "shape [23]"),
    (lambda b: b["inputs"][0]["data"].__setitem__(5, "bm90IGFuIGltYWdl"), 400, "camera 'front', frame 1"),
    (lambda b: b["inputs"][1]["data"].__setitem__(4, 99.0), 422, "ego_states.0.velocity.0"),
    (lambda b: b["inputs"][1]["data"].__setitem__(0, 0.5), 422, "one-hot"),
    (lambda b: b["inputs"][1].update(datatype="FP64"), 422, "datatype FP64"),
    (lambda b: b["inputs"].append({"name": "extra", "datatype": "FP32", "shape": [1], "data": [1]}), 422, "extra"),
    (lambda b: b.update(outputs=[{"name": "video"}]), 422, "video"),
    (lambda b: b.update(parameters={"priority": 1}), 422, "priority"),
    (lambda b: b["inputs"][1].update(data=[b["inputs"][1]["data"][:7], b["inputs"][1]["data"][7:16],
                                           b["inputs"][1]["data"][16:24], b["inputs"][1]["data"][24:]]),
     422, "not shaped [4, 8]"),
])
def test_bad_inference_requests_get_the_plan_errors_in_the_protocol_body(served, images, edit, status, says):
    name = served.rt.model_info["name"]
    body = {"inputs": [{"name": "images", "datatype": "BYTES", "shape": [24],
                        "data": [base64.b64encode(b).decode() for b in ordered(images)]},
                       {"name": "ego_states", "datatype": "FP32", "shape": [4, 8],
                        "data": ego_matrix().reshape(-1).tolist()}]}
    edit(body)
    r = httpx.post(f"{served.url}/v2/models/{name}/infer", json=body, timeout=30)
    assert r.status_code == status, r.text
    assert isinstance(r.json()["error"], str) and says in r.json()["error"]


def test_unknown_model_and_unmeetable_deadline_are_refused_like_the_plan(served, images):
    client = http.InferenceServerClient(served.url.removeprefix("http://"))
    from tritonclient.utils import InferenceServerException

    try:
        with pytest.raises(InferenceServerException, match="unknown model"):
            client.infer("nope", triton_inputs(images, seed=1))
        body = {"inputs": [{"name": "images", "datatype": "BYTES", "shape": [24],
                            "data": [base64.b64encode(b).decode() for b in ordered(images)]},
                           {"name": "ego_states", "datatype": "FP32", "shape": [4, 8],
                            "data": ego_matrix().reshape(-1).tolist()}]}
        r = httpx.post(f"{served.url}/v2/models/{served.rt.model_info['name']}/infer", timeout=30,
                       headers={"X-Request-Timeout-Ms": "0.001"}, json=body)
        assert r.status_code == 503 and isinstance(r.json()["error"], str), r.text
        r = httpx.post(f"{served.url}/v2/models/{served.rt.model_info['name']}/infer", timeout=30,
                       json={**body, "parameters": {"timeout": 1}})  # Triton's timeout: microseconds
        assert r.status_code == 503, r.text
    finally:
        client.close()


def kserve_body(name, images, binary: bool, model_name=None):
    """The body kserve 0.21.0's `InferRequest.to_rest()` sends (checked against that client in a separate
    environment: it pins protobuf<7, which this one's ray and grpc packages do not allow): `id`, `model_name` and
    the inputs; with binary data each input's `binary_data_size` and the tensors after the JSON, JSON form's BYTES
    as text (base64 images). Returns (body, headers)."""
    ego = ego_matrix()
    tensors = [("images", "BYTES", [24], ordered(images)), ("ego_states", "FP32", [4, 8], ego),
               ("seed", "INT64", [1], np.asarray([5], np.int64))]
    inputs, raw = [], []
    for tname, datatype, shape, value in tensors:
        t = {"name": tname, "shape": shape, "datatype": datatype}
        if binary:
            blob = (b"".join(len(b).to_bytes(4, "little") + b for b in value) if datatype == "BYTES"
                    else value.tobytes())
            t["parameters"] = {"binary_data_size": len(blob)}
            raw.append(blob)
        else:
            t["data"] = ([base64.b64encode(b).decode() for b in value] if datatype == "BYTES"
                         else value.reshape(-1).tolist())
        inputs.append(t)
    head = json.dumps({"id": "kserve-1", "model_name": model_name or name, "inputs": inputs}).encode()
    if not binary:
        return head, {"content-type": "application/json"}
    return head + b"".join(raw), {"content-type": "application/octet-stream",
                                  "inference-header-content-length": str(len(head))}


@pytest.mark.parametrize("binary", [False, True], ids=["json", "binary"])
def test_kserve_clients_body_with_model_name_plans_and_another_name_is_404(served, images, binary):
    name = served.rt.model_info["name"]
    url = f"{served.url}/v2/models/{name}/infer"
    body, headers = kserve_body(name, images, binary)
    r = httpx.post(url, content=body, headers=headers, timeout=30)
    assert r.status_code == 200, r.text
    out = {o["name"]: o for o in r.json()["outputs"]}
    assert r.json()["model_name"] == name and r.json()["id"] == "kserve-1" and out["seed"]["data"] == [5]
    np.testing.assert_array_equal(np.asarray(out["trajectory"]["data"], np.float32).reshape(12, 3),
                                  reference(served, images, 5))
    # the body names another model than the path: the same 404 as a path naming it
    body, headers = kserve_body(name, images, binary, model_name="other")
    r = httpx.post(url, content=body, headers=headers, timeout=30)
    path_404 = httpx.post(f"{served.url}/v2/models/other/infer", content=body, headers=headers, timeout=30)
    assert r.status_code == path_404.status_code == 404 and r.json() == path_404.json(), r.text
    assert r.json()["error"] == f"unknown model 'other'; this server serves {name!r}"


@pytest.mark.parametrize("parameters, field", [
    ({"timeout": "10000000"}, "parameters.timeout"), ({"timeout": 10000000.0}, "parameters.timeout"),
    ({"timeout": 1e7}, "parameters.timeout"), ({"timeout": True}, "parameters.timeout"),
    ({"binary_data_output": "true"}, "parameters.binary_data_output"),
    ({"binary_data_output": 1}, "parameters.binary_data_output"),
])
def test_oip_parameters_are_strict_json_types_never_coerced(served, images, parameters, field):
    """As /v1's numbers: an integer is a JSON integer (1e7 and 10000000.0 are JSON floats: refused), a boolean
    true or false; a 422 whose message names the field."""
    name = served.rt.model_info["name"]
    body = json.loads(kserve_body(name, images, binary=False)[0])
    raw = json.dumps({**body, "parameters": parameters})
    if parameters.get("timeout") == 1e7:
        raw = raw.replace("10000000.0", "1e7")  # the exponent form as a client may write it
    r = httpx.post(f"{served.url}/v2/models/{name}/infer", content=raw, timeout=30,
                   headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.json()["error"].startswith(f"{field}: Input should be a valid"), r.text


@pytest.mark.parametrize("edit, field", [
    (lambda b: b["inputs"][2].update(shape=["1"]), "inputs.2.shape.0"),
    (lambda b: b["inputs"][2].update(shape=[1.0]), "inputs.2.shape.0"),
    (lambda b: b.update(outputs=[{"name": "seed", "parameters": {"binary_data": "false"}}]),
     "outputs.0.parameters.binary_data"),
    (lambda b: b.update(model_name=7), "model_name"),
])
def test_every_field_of_an_inference_request_is_strict(served, images, edit, field):
    name = served.rt.model_info["name"]
    body = json.loads(kserve_body(name, images, binary=False)[0])
    edit(body)
    r = httpx.post(f"{served.url}/v2/models/{name}/infer", json=body, timeout=30)
    assert r.status_code == 422 and r.json()["error"].startswith(f"{field}: "), r.text
