"""Triton's HTTP extensions and the versioned Open Inference Protocol routes as tritonclient calls them: metadata,
readiness and inference of the served version (another version 404), the model configuration, statistics, the
repository index, and server metadata listing exactly the extensions served."""

import httpx
import numpy as np
import pytest

from planner_service.client import sample_images
from tests.test_server_oip import ordered, reference, triton_inputs

http = pytest.importorskip("tritonclient.http")
from tritonclient.utils import InferenceServerException  # noqa: E402  (tritonclient is optional)


@pytest.fixture(scope="module")
def client(served):
    c = http.InferenceServerClient(served.url.removeprefix("http://"))
    yield c
    c.close()


@pytest.fixture(scope="module")
def images():
    return sample_images(130, 74)


def test_versioned_metadata_readiness_and_inference_of_the_served_version(served, client, images):
    name, version = served.rt.model_info["name"], served.rt.model_info["version"]
    meta = client.get_model_metadata(name, model_version=version)
    assert meta == client.get_model_metadata(name) and meta["versions"] == [version]
    assert client.is_model_ready(name, version)
    result = client.infer(name, triton_inputs(images, seed=11), model_version=version)
    np.testing.assert_array_equal(result.as_numpy("trajectory"), reference(served, images, 11))
    assert result.get_response()["model_version"] == version


def test_an_unknown_version_is_404_with_the_served_one_named(served, client, images):
    name, version = served.rt.model_info["name"], served.rt.model_info["version"]
    other = "1" if version != "1" else "2"
    says = f"unknown version '{other}' of model {name!r}; this server serves version {version!r}"
    for path in ("", "/ready", "/config", "/stats"):
        r = httpx.get(f"{served.url}/v2/models/{name}/versions/{other}{path}")
        assert r.status_code == 404 and r.json() == {"error": says}, path
    with pytest.raises(InferenceServerException, match="unknown version"):
        client.get_model_metadata(name, model_version=other)
    assert not client.is_model_ready(name, other)
    with pytest.raises(InferenceServerException, match="unknown version"):
        client.infer(name, triton_inputs(images, seed=1), model_version=other)
    r = httpx.get(f"{served.url}/v2/models/nope/versions/{version}")
    assert r.status_code == 404 and r.json()["error"].startswith("unknown model 'nope'")


def test_model_config_holds_the_metadata_tensors_in_tritons_types(served, client):
    name, version = served.rt.model_info["name"], served.rt.model_info["version"]
    config = client.get_model_config(name)
    assert config == client.get_model_config(name, model_version=version)
    assert config["name"] == name and config["max_batch_size"] == 0
    assert [(t["name"], t["data_type"], t["dims"], t["optional"]) for t in config["input"]] == [
        ("images", "TYPE_STRING", [24], False), ("ego_states", "TYPE_FP32", [4, 8], False),
        ("seed", "TYPE_INT64", [1], True)]
    assert [(t["name"], t["data_type"], t["dims"]) for t in config["output"]] == [
        ("trajectory", "TYPE_FP32", [12, 3]), ("navsim_trajectory", "TYPE_FP32", [8, 3]), ("seed", "TYPE_INT64", [1]),
        ("attention", "TYPE_FP32", [2, 14])]
    with pytest.raises(InferenceServerException, match="unknown model"):
        client.get_model_config("nope")


def test_statistics_count_plans_and_time_the_stages_the_server_measures(served, client, images):
    name, version = served.rt.model_info["name"], served.rt.model_info["version"]
    (before,) = client.get_inference_statistics(name)["model_stats"]
    client.infer(name, triton_inputs(images, seed=2))
    bad = triton_inputs(images, seed=2)[:1]  # no ego states: 422
    with pytest.raises(InferenceServerException):
        client.infer(name, bad)
    (after,) = client.get_inference_statistics(name, model_version=version)["model_stats"]
    assert after["name"] == name and after["version"] == version
    assert after["inference_count"] == before["inference_count"] + 1
    assert after["execution_count"] == before["execution_count"] + 1
    stats, was = after["inference_stats"], before["inference_stats"]
    assert stats["success"]["count"] == was["success"]["count"] + 1
    assert stats["fail"]["count"] == was["fail"]["count"] + 1 and stats["fail"]["ns"] == 0
    for stage in ("success", "queue", "compute_input", "compute_infer"):
        assert stats[stage]["ns"] > was[stage]["ns"], stage
    assert stats["queue"]["count"] == was["queue"]["count"] + 1
    assert stats["compute_infer"]["count"] == was["compute_infer"]["count"] + 1
    assert client.get_inference_statistics()["model_stats"][0]["name"] == name  # every model: the one
    with pytest.raises(InferenceServerException, match="unknown model"):
        client.get_inference_statistics("nope")


def test_repository_index_lists_the_served_model(served, client):
    name, version = served.rt.model_info["name"], served.rt.model_info["version"]
    ready = [{"name": name, "version": version, "state": "READY", "reason": ""}]
    assert client.get_model_repository_index() == ready
    assert httpx.post(f"{served.url}/v2/repository/index", json={"ready": True}).json() == ready
    r = httpx.post(f"{served.url}/v2/repository/index", json={"ready": "yes"})
    assert r.status_code == 422 and r.json()["error"].startswith("ready: ")
    assert httpx.post(f"{served.url}/v2/repository/index", content=b"{").status_code == 400
    assert httpx.post(f"{served.url}/v2/repository/models/{name}/unload").status_code == 404  # not served


def test_server_metadata_lists_exactly_the_extensions_served(client):
    assert client.get_server_metadata()["extensions"] == ["binary_tensor_data", "model_configuration", "statistics"]
