"""A small Python client for the planning service (httpx + pydantic; numpy/OpenCV only to encode arrays).

    from planner_service.client import PlannerClient, sample_images
    with PlannerClient("http://127.0.0.1:8000", token=None) as c:
        r = c.plan(sample_images(), ego_states=[{"command": "straight", "velocity": [8, 0],
                                                 "acceleration": [0, 0]}] * 4, seed=7)
        print(r.navsim_trajectory[-1], r.timing_ms.total)

Images are keyed `{camera}_{t}` for `plan` (t = 0 oldest) and by camera for `plan_vehicle`; each value is JPEG
or PNG bytes, a file path, or an RGB uint8 array (encoded here as JPEG). Answers are the server's own
response models; an error answer raises `PlannerError` with the server's code and message. `explain=True` (or
"layers") asks for the answer's `attention`: the action tokens' attention shares per Euler step, on the state,
each camera x reference latent frame and the actions themselves (`r.attention.steps[0].cameras["rear_left"]`).
`imagine` (a server with the imagine setting and a two-branch checkpoint) also answers the six imagined future views,
`r.frames["front_3"]` a base64 PNG.

A plan call with `timeout_ms` waits for its answer that long plus `deadline_slack_s` (the way back), not the
client's general `timeout`: the server answers plan or 503 by the deadline, so a call that hears nothing by then
(a stalled server, a lost network) raises `PlannerTimeout` instead of blocking a vehicle's control loop. The bound
holds for each phase (connect, upload, wait for the answer), as httpx times them.

It depends on nothing of the server: the API models are `planner_service.schemas`, the synthetic frames
`planner_service.samples`, and httpx is a base dependency, so a plain `pip install planner-service` runs it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import httpx

from planner_service.samples import sample_ego_states, sample_images  # noqa: F401  (re-exported for callers)
from planner_service.schemas import ImagineResponse, PlanResponse, VehiclePlanResponse

ImageLike = Any  # bytes | str | Path | numpy uint8 (H, W, 3) RGB


class PlannerError(Exception):
    def __init__(self, status: int, code: str, message: str, detail: dict | None = None, headers=None):
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message = status, code, message
        self.detail = detail or {}
        self.headers = dict(headers or {})


class PlannerTimeout(TimeoutError):
    """No answer by the request's deadline (+ the client's slack): the server, or the way to it, stalled."""


class PlannerClient:
    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 10.0,
                 deadline_slack_s: float = 0.25):
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=base_url, headers=headers, timeout=timeout)
        self.deadline_slack_s = deadline_slack_s

    def __enter__(self) -> "PlannerClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # -- planning -------------------------------------------------------------------------------------
    def plan(self, images: Mapping[str, ImageLike], ego_states: Sequence[Mapping], *, seed: int | None = None,
             timeout_ms: float | None = None, request_id: str | None = None,
             explain: bool | str = False) -> PlanResponse:
        """POST /v1/plan with the whole history (24 images, 4 ego states oldest first)."""
        body = _fields(ego_states=[dict(s) for s in ego_states], seed=seed, timeout_ms=timeout_ms,
                       explain=explain or None)
        r = self._post("/v1/plan", body, images, request_id, timeout_ms)
        return PlanResponse.model_validate(r)

    def imagine(self, images: Mapping[str, ImageLike], ego_states: Sequence[Mapping], *, seed: int | None = None,
                timeout_ms: float | None = None, request_id: str | None = None,
                explain: bool | str = False) -> ImagineResponse:
        """POST /v1/imagine with /v1/plan's inputs: the plan and the imagined future views (base64 PNG frames)."""
        body = _fields(ego_states=[dict(s) for s in ego_states], seed=seed, timeout_ms=timeout_ms,
                       explain=explain or None)
        return ImagineResponse.model_validate(self._post("/v1/imagine", body, images, request_id, timeout_ms))

    def plan_vehicle(self, vehicle_id: str, images: Mapping[str, ImageLike], ego_state: Mapping, timestamp: float,
                     *, seed: int | None = None, timeout_ms: float | None = None, request_id: str | None = None,
                     explain: bool | str = False) -> VehiclePlanResponse:
        """POST /v1/vehicles/{id}/plan with the current frame of each camera."""
        body = _fields(timestamp=timestamp, ego_state=dict(ego_state), seed=seed, timeout_ms=timeout_ms,
                       explain=explain or None)
        r = self._post(f"/v1/vehicles/{vehicle_id}/plan", body, images, request_id, timeout_ms)
        return VehiclePlanResponse.model_validate(r)

    def end_session(self, vehicle_id: str) -> bool:
        """DELETE the vehicle's session; False if the server had none."""
        r = self._http.delete(f"/v1/vehicles/{vehicle_id}")
        if r.status_code == 404:
            return False
        _raise_for(r)
        return True

    # -- metadata and health ----------------------------------------------------------------------------
    def model(self) -> dict:
        return _json(self._http.get("/v1/model"))

    def live(self) -> bool:
        return self._http.get("/v2/health/live").status_code == 200

    def ready(self) -> bool:
        return self._http.get("/v2/health/ready").status_code == 200

    def metrics(self) -> str:
        r = self._http.get("/metrics")
        _raise_for(r)
        return r.text

    def _post(self, path: str, body: dict, images: Mapping[str, ImageLike], request_id: str | None,
              timeout_ms: float | None) -> dict:
        files = [("request", ("request.json", json.dumps(body).encode(), "application/json"))]
        files += [(key, (f"{key}.jpg", encode_image(img), "application/octet-stream")) for key, img in images.items()]
        headers = {"X-Request-ID": request_id} if request_id else {}
        wait = httpx.USE_CLIENT_DEFAULT
        if timeout_ms is not None:  # in the header too, so a request that cannot be met is refused before upload
            headers["X-Request-Timeout-Ms"] = f"{timeout_ms:g}"
            wait = httpx.Timeout(timeout_ms / 1e3 + self.deadline_slack_s)
        try:
            return _json(self._http.post(path, files=files, headers=headers, timeout=wait))
        except httpx.TimeoutException as exc:
            raise PlannerTimeout(f"no answer from {path} within its deadline ({timeout_ms} ms) + "
                                 f"{self.deadline_slack_s} s") from exc


def _fields(**kw) -> dict:
    return {k: v for k, v in kw.items() if v is not None}


def _raise_for(r: httpx.Response) -> None:
    if r.status_code < 400:
        return
    try:
        err = r.json()["error"]
    except (ValueError, KeyError, TypeError):
        raise PlannerError(r.status_code, "http_error", r.text[:200], headers=r.headers) from None
    detail = {k: v for k, v in err.items() if k not in ("code", "message")}
    raise PlannerError(r.status_code, err.get("code", "error"), err.get("message", ""), detail, r.headers)


def _json(r: httpx.Response) -> dict:
    _raise_for(r)
    return r.json()


def encode_image(img: ImageLike, quality: int = 90) -> bytes:
    """bytes as they are; a path read from disk; an RGB uint8 (H, W, 3) array encoded as JPEG."""
    if isinstance(img, (bytes, bytearray, memoryview)):
        return bytes(img)
    if isinstance(img, (str, Path)):
        return Path(img).read_bytes()
    import cv2
    import numpy as np

    arr = np.asarray(img)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"an image array must be uint8 (H, W, 3) RGB, got {arr.dtype} {arr.shape}")
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(arr[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()
