"""HTTP routes: the /v1 planning API, Open Inference Protocol health/metadata, /metrics, /openapi.json.

Handlers are transport only: read the body (size-limited), hand parsing and image decoding to a thread,
enqueue the job on the inference worker and await it, shape the response. No torch runs here.
"""

from __future__ import annotations

import asyncio
import secrets
import time

import numpy as np
from fastapi import APIRouter, Depends, Path, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from planner_service.preprocess import InputError, decode_camera_set, decode_frames
from planner_service import schemas
from planner_service.server.deps import deadline, get_runtime, header_timeout_ms, request_id, require_token
from planner_service.server.errors import DeadlineExpired, InvalidInput, MalformedRequest, NotFound
from planner_service.server.parsing import read_body, split_body
from planner_service.server.worker import Job

# Image bytes that are not an image are malformed (400); a real image the planner refuses is invalid (422).
_MALFORMED_IMAGE = {"undecodable", "unsupported_format", "empty_image", "bad_image_type"}
VEHICLE_ID = Path(pattern=r"^[A-Za-z0-9._:-]{1,64}$", description="the vehicle's stable id")
_ERRORS = {c: {"model": schemas.ErrorResponse} for c in (400, 401, 409, 413, 415, 422, 503)}


def _body_doc(multipart_model, json_model, image_keys: str) -> dict:
    ref = "#/components/schemas/{}"
    return {"requestBody": {"required": True, "content": {
        "multipart/form-data": {"schema": {
            "type": "object", "required": ["request"],
            "properties": {"request": {"$ref": ref.format(multipart_model.__name__)}},
            "additionalProperties": {"type": "string", "format": "binary"},
            "description": f"a JSON part `request`, then one JPEG/PNG part per image named {image_keys}"}},
        "application/json": {"schema": {"$ref": ref.format(json_model.__name__)}},
    }}}


REQUEST_MODELS = (schemas.PlanRequest, schemas.PlanRequestJSON, schemas.VehicleFrame, schemas.VehicleFrameJSON)

api = APIRouter(dependencies=[Depends(require_token)], responses=_ERRORS)
probes = APIRouter()


# -- /v1 --------------------------------------------------------------------------------------------------

@api.post("/v1/plan", response_model=schemas.PlanResponse, tags=["plan"],
          openapi_extra=_body_doc(schemas.PlanRequest, schemas.PlanRequestJSON, "`{camera}_{t}` (t = 0 oldest)"))
async def plan(request: Request, rt=Depends(get_runtime), rid: str = Depends(request_id),
               timeout_ms: float | None = Depends(header_timeout_ms)):
    """Plan from the full history: 24 images (6 cameras x 4 frames) and 4 ego states."""
    rt.require_serving()
    body = await read_body(request, rt.settings.max_body_bytes)
    t0 = time.monotonic()
    req, mosaics = await run_in_threadpool(_parse_history, rt, request.headers.get("content-type", ""), body)
    decode_ms = (time.monotonic() - t0) * 1e3
    ego = np.asarray([s.vector() for s in req.ego_states], np.float32)  # (history, 8)
    return await _run(request, rt, req, timeout_ms, mosaics, ego, decode_ms, rid)


@api.post("/v1/vehicles/{vehicle_id}/plan", response_model=schemas.VehiclePlanResponse, tags=["plan"],
          openapi_extra=_body_doc(schemas.VehicleFrame, schemas.VehicleFrameJSON, "`{camera}` (the current frame)"))
async def plan_vehicle(request: Request, vehicle_id: str = VEHICLE_ID, rt=Depends(get_runtime),
                       rid: str = Depends(request_id), timeout_ms: float | None = Depends(header_timeout_ms)):
    """Streaming at ~2 Hz: the 6 current images, the current ego state and the frame timestamp; the server
    keeps the vehicle's last 4 steps."""
    rt.require_serving()
    body = await read_body(request, rt.settings.max_body_bytes)
    t0 = time.monotonic()
    req, frame = await run_in_threadpool(_parse_step, rt, request.headers.get("content-type", ""), body)
    decode_ms = (time.monotonic() - t0) * 1e3
    hist = rt.sessions.push(vehicle_id, req.timestamp, frame, np.asarray(req.ego_state.vector(), np.float32))
    out = await _run(request, rt, req, timeout_ms, hist.mosaics, hist.ego_states, decode_ms, rid)
    out.update(vehicle_id=vehicle_id, history_frames=hist.frames, history_padded=hist.padded,
               history_reset=hist.reset)
    return out


@api.delete("/v1/vehicles/{vehicle_id}", status_code=204, tags=["plan"])
async def end_session(vehicle_id: str = VEHICLE_ID, rt=Depends(get_runtime)):
    """End a vehicle's streaming session (its history is forgotten)."""
    if rt.sessions is None or not rt.sessions.end(vehicle_id):
        raise NotFound(f"no session for vehicle {vehicle_id!r}")
    return Response(status_code=204)


@api.get("/v1/model", tags=["model"])
async def model(rt=Depends(get_runtime)):
    """The served checkpoint, its config summary and the execution settings."""
    return rt.describe()


# -- Open Inference Protocol v2 ------------------------------------------------------------------------

@probes.get("/v2/health/live", tags=["health"])
async def live(rt=Depends(get_runtime)):
    if rt.status == "failed":
        return JSONResponse({"live": False, "status": rt.status}, status_code=503)
    return {"live": True}


@probes.get("/v2/health/ready", tags=["health"])
async def ready(rt=Depends(get_runtime)):
    return JSONResponse({"ready": rt.ready, "status": rt.status}, status_code=200 if rt.ready else 503)


@api.get("/v2/models/{name}", tags=["model"])
async def model_metadata(name: str, rt=Depends(get_runtime)):
    rt.require_model(name)
    cfg = rt.planner.cfg
    h, w = cfg.view_height, cfg.mosaic_width
    return {
        "name": name, "versions": [rt.model_info["version"]], "platform": "pytorch",
        "inputs": [
            {"name": "images", "datatype": "BYTES", "shape": [cfg.history * len(cfg.cameras)]},
            {"name": "ego_states", "datatype": "FP32", "shape": [cfg.history, cfg.state_dim]},
            {"name": "mosaics", "datatype": "UINT8", "shape": [cfg.history, h, w, 3]},
        ],
        "outputs": [{"name": "trajectory", "datatype": "FP32", "shape": [cfg.action_tokens, 3]}],
    }


@api.get("/v2/models/{name}/ready", tags=["health"])
async def model_ready(name: str, rt=Depends(get_runtime)):
    rt.require_model(name)
    return JSONResponse({"name": name, "ready": rt.ready}, status_code=200 if rt.ready else 503)


@api.get("/metrics", tags=["metrics"])
async def metrics(rt=Depends(get_runtime)):
    return Response(rt.metrics.render(), media_type="text/plain; version=0.0.4; charset=utf-8")


@api.get("/openapi.json", include_in_schema=False)
async def openapi(request: Request):
    return request.app.openapi()


# -- shared steps ---------------------------------------------------------------------------------------

def _parse_history(rt, content_type: str, body: bytes):
    """Worker-thread part of /v1/plan: body -> (PlanRequest, mosaics (history, H, mosaic_w, 3) uint8)."""
    req, images = split_body(content_type, body, schemas.PlanRequest, schemas.PlanRequestJSON)
    cfg = rt.planner.cfg
    if len(req.ego_states) != cfg.history:
        raise InvalidInput(f"ego_states must hold {cfg.history} states (oldest first), got {len(req.ego_states)}",
                           field="ego_states")
    try:
        return req, decode_frames(images, cfg, fast=rt.settings.fast_decode, pool=rt.decode_pool)
    except InputError as exc:
        key = f"{exc.camera}_{exc.frame}" if exc.camera and exc.frame is not None else None
        raise _image_error(exc, key) from None


def _parse_step(rt, content_type: str, body: bytes):
    """Worker-thread part of streaming: body -> (VehicleFrame, mosaic (H, mosaic_w, 3) uint8)."""
    req, images = split_body(content_type, body, schemas.VehicleFrame, schemas.VehicleFrameJSON)
    try:
        return req, decode_camera_set(images, rt.planner.cfg, fast=rt.settings.fast_decode, pool=rt.decode_pool)
    except InputError as exc:
        raise _image_error(exc, exc.camera) from None


def _image_error(exc: InputError, field: str | None):
    """preprocess.InputError -> 400/422 keeping its code, naming the image part, camera and frame."""
    cls = MalformedRequest if exc.code in _MALFORMED_IMAGE else InvalidInput
    return cls(str(exc), code=exc.code, field=field, camera=exc.camera, frame=exc.frame)


async def _run(request: Request, rt, req, header_timeout: float | None, mosaics, ego: np.ndarray,
               decode_ms: float, rid: str) -> dict:
    """Enqueue one plan on the worker, await it, shape the common response fields."""
    due = deadline(request, header_timeout, req.timeout_ms)
    if time.monotonic() >= due:
        raise DeadlineExpired()  # decoding alone used the budget: never queue stale work
    seed = req.seed if req.seed is not None else secrets.randbits(31)
    rt.metrics.decode_duration.observe(decode_ms / 1e3)
    job = Job(mosaics=mosaics, ego_states=ego, seed=seed, deadline=due)
    future = rt.worker.submit(job)
    try:
        plan, queue_ms = await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(future)), due - time.monotonic())
    except TimeoutError:
        if future.cancel():  # still queued: the worker will skip it, so answer now rather than when it is popped
            raise DeadlineExpired() from None
        plan, queue_ms = await asyncio.wrap_future(future)  # already computing: its answer is moments away
    total = (time.monotonic() - request.scope["state"]["t_arrival"]) * 1e3
    return response_fields(plan, rt.model_info, rid, decode_ms=decode_ms, queue_ms=queue_ms, total_ms=total)


def model_info(info) -> dict:
    """schemas.ModelInfo fields of a checkpoint.CheckpointInfo."""
    return {"name": info.name, "version": str(info.version), "sha256": info.sha256, "trained": bool(info.trained)}


def response_fields(plan, model: dict, rid: str, decode_ms: float, queue_ms: float, total_ms: float) -> dict:
    """The fields every plan response shares (schemas.PlanResponse), from a planner.Plan."""
    pose = lambda t, p: {"t": float(t), "x": float(p[0]), "y": float(p[1]), "heading": float(p[2])}  # noqa: E731
    trajectory = [pose(t, p) for t, p in zip(plan.times, plan.poses)]
    timing = {k: plan.timing_ms[k] for k in ("vis_enc", "core_gen", "other")}
    return {
        "request_id": rid, "trajectory": trajectory, "navsim_trajectory": trajectory[:len(plan.navsim)],
        "seed": plan.seed, "timing_ms": {"decode": decode_ms, **timing, "queue": queue_ms, "total": total_ms},
        "model": model,
    }
