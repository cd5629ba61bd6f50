"""Triton's HTTP extensions of the Open Inference Protocol, as far as they mean something for one served model.

- model configuration (`GET /v2/models/{name}[/versions/{version}]/config`): the tensor specs of the model
  metadata in Triton's model-config JSON (`data_type` TYPE_*, `dims`, `optional`), `max_batch_size` 0 (the shapes
  hold no batch dimension: the worker batches requests itself);
- statistics (`GET /v2/models[/{name}[/versions/{version}]]/stats`): Triton's per-model counts and cumulative
  nanoseconds, read from the Prometheus series the service already keeps (server/metrics.py) for every plan of the
  model, /v1 and /v2 alike: `success` and `fail` count the answers of the plan routes by status; `success.ns`
  holds the time of all of them, failures included, and `fail.ns` is 0, since answers are timed by route, not by
  outcome; `queue` is the wait for the worker, `compute_input` the body parse and image decode, `compute_infer`
  the model's stages (per batch); `inference_count` the plans run, `execution_count` the batches. Not measured, so
  not reported: `compute_output`, `last_inference`, `batch_stats`. Per process: behind Ray Serve, per replica;
- the repository index (`POST /v2/repository/index`): the one model, READY or UNAVAILABLE. Loading and unloading
  (the rest of the `model_repository` extension) are not served: the server loads its one checkpoint at start.
`EXTENSIONS` is what `GET /v2` lists: exactly the extensions served in full.
What it does not know: HTTP (routes.py), the metrics' recording (metrics.py).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, ValidationError

from planner_service.server import oip
from planner_service.server.errors import InvalidInput, MalformedRequest

EXTENSIONS = ["binary_tensor_data", "model_configuration", "statistics"]
PLAN_HANDLERS = frozenset({"/v1/plan", "/v1/vehicles/{vehicle_id}/plan", "/v2/models/{name}/infer",
                           "/v2/models/{name}/versions/{version}/infer"})
_CONFIG_TYPES = {"BYTES": "TYPE_STRING", "FP32": "TYPE_FP32", "INT64": "TYPE_INT64"}
_OPTIONAL_INPUTS = {"seed"}


class RepositoryIndexRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    ready: bool = False  # only the models ready to serve
    repository_name: str = ""  # Triton's; this server has one repository, the served checkpoint


def model_config(name: str, cfg) -> dict:
    """Triton's model configuration of the served model: the metadata's tensors as TYPE_* / dims."""
    def spec(t: dict, is_input: bool) -> dict:
        out = {"name": t["name"], "data_type": _CONFIG_TYPES[t["datatype"]], "dims": t["shape"]}
        return {**out, "optional": t["name"] in _OPTIONAL_INPUTS} if is_input else out

    return {"name": name, "platform": "pytorch", "max_batch_size": 0,
            "input": [spec(t, True) for t in oip.metadata_inputs(cfg)],
            "output": [spec(t, False) for t in oip.metadata_outputs(cfg)]}


def model_stats(name: str, version: str, metrics) -> dict:
    """Triton's statistics of the served model from the service's Prometheus series (see the module docstring)."""
    ok = failed = 0
    for s in _samples(metrics.requests, "_total"):
        if s.labels["handler"] in PLAN_HANDLERS:
            if s.labels["code"].startswith("2"):
                ok += int(s.value)
            else:
                failed += int(s.value)
    answered_s = sum(s.value for s in _samples(metrics.request_duration, "_sum")
                     if s.labels["handler"] in PLAN_HANDLERS)
    stage_counts = [s.value for s in _samples(metrics.stage_duration, "_count")]
    stage_s = sum(s.value for s in _samples(metrics.stage_duration, "_sum"))
    return {
        "name": name, "version": version,
        "inference_count": int(_total(metrics.batch_size, "_sum")),
        "execution_count": int(_total(metrics.batch_size, "_count")),
        "inference_stats": {
            "success": _stat(ok, answered_s), "fail": _stat(failed, 0.0),
            "queue": _stat(_total(metrics.queue_duration, "_count"), _total(metrics.queue_duration, "_sum")),
            "compute_input": _stat(_total(metrics.decode_duration, "_count"),
                                   _total(metrics.decode_duration, "_sum")),
            "compute_infer": _stat(max(stage_counts, default=0), stage_s),
        },
    }


def repository_index(name: str, version: str, ready: bool, body: bytes) -> list[dict]:
    """The repository index: the served model, READY or UNAVAILABLE; `{"ready": true}` lists ready ones only."""
    try:
        req = RepositoryIndexRequest.model_validate_json(body) if body.strip() else RepositoryIndexRequest()
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"])
        cls = MalformedRequest if first["type"] == "json_invalid" else InvalidInput
        raise cls(f"{field}: {first['msg']}" if field else first["msg"], field=field or None) from None
    if req.ready and not ready:
        return []
    state = "READY" if ready else "UNAVAILABLE"
    return [{"name": name, "version": version, "state": state, "reason": "" if ready else "not ready"}]


def _stat(count: float, seconds: float) -> dict:
    return {"count": int(count), "ns": int(round(seconds * 1e9))}


def _samples(metric, suffix: str):
    for family in metric.collect():
        for s in family.samples:
            if s.name.endswith(suffix):
                yield s


def _total(metric, suffix: str) -> float:
    return sum(s.value for s in _samples(metric, suffix))
