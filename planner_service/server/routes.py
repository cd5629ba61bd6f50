"""HTTP routes: the /v1 planning API, Open Inference Protocol health, metadata and inference (per version too) with
Triton's model configuration, statistics and repository index (triton.py), /metrics, and the
documentation (/openapi.json, /docs, /redoc, their assets served from the installed package, never a CDN; the
document itself is built in openapi.py).

Handlers are transport only: admit, read the body, hand parsing and image decoding to a thread, enqueue the
job on the inference worker and await it, shape the response (`intake.PlanIntake` holds the deadline over all
of it). No torch runs here. Streaming frames of one vehicle take their turn in arrival order and enter the
vehicle's history only once validated and accepted by the worker's queue (sessions.py).
"""

from __future__ import annotations

import base64
import json
import secrets
import time
from importlib.resources import files

import numpy as np
from fastapi import APIRouter, Depends, Path, Request, Response
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse
from starlette.concurrency import run_in_threadpool

from planner_service import __version__, schemas
from planner_service.imagine import png_frames
from planner_service.preprocess import DecodeLimits, InputError, decode_camera_set, decode_frames
from planner_service.responses import pose_list, response_fields
from planner_service.server import oip, triton
from planner_service.server.deps import get_runtime, header_timeout_ms, request_id, require_docs_token, require_token
from planner_service.server.errors import DeadlineExpired, InvalidInput, MalformedRequest, NotFound
from planner_service.server.intake import PlanIntake
from planner_service.server.parsing import split_body

# Image bytes that are not an image are malformed (400); a real image the planner refuses is invalid (422).
_MALFORMED_IMAGE = {"undecodable", "unsupported_format", "empty_image", "bad_image_type"}
# Not starting with a dot: "." and ".." are not path segments a client can send.
VEHICLE_ID = Path(pattern=r"^[A-Za-z0-9_:-][A-Za-z0-9._:-]{0,63}$", description="the vehicle's stable id")
_WHEN = {
    400: "body, header or image bytes unreadable", 401: "bearer token missing or wrong",
    404: "unknown model, session or route", 409: "streaming timestamp not after the vehicle's last one",
    413: "body, part count, part headers or JSON values over their limits", 415: "neither multipart/form-data nor JSON",
    422: "valid syntax, invalid content", 503: "overload, deadline, admission, not ready",
}


def _answers(*codes: int, protocol: bool = False) -> dict:
    """The error answers of a route: /v1's {"error": {"code", "message", ...}}, /v2's (`protocol`)
    {"error": "<message>"}."""
    model = schemas.OIPError if protocol else schemas.ErrorResponse
    return {c: {"model": model, "description": _WHEN[c]} for c in codes}


_PLAN_ERRORS = _answers(400, 401, 413, 415, 422, 503)
DOCS_ASSETS = "/docs/assets"
_DOCS_FILES = {"swagger-ui-bundle.js": "text/javascript", "swagger-ui.css": "text/css",
               "redoc.standalone.js": "text/javascript", "favicon.png": "image/png"}

api = APIRouter(dependencies=[Depends(require_token)])
probes = APIRouter()
docs = APIRouter(dependencies=[Depends(require_docs_token)])


# -- /v1 --------------------------------------------------------------------------------------------------

@api.post("/v1/plan", response_model=schemas.PlanResponse, response_model_exclude_unset=True, tags=["plan"],
          responses=_PLAN_ERRORS)
async def plan(request: Request, rt=Depends(get_runtime), rid: str = Depends(request_id),
               timeout_ms: float | None = Depends(header_timeout_ms)):
    """Plan from the full history: 24 images (6 cameras x 4 frames) and 4 ego states."""
    rt.require_serving()
    async with PlanIntake(request, rt, "plan", timeout_ms) as intake:
        req, mosaics = await intake.parse(_parse_history, await intake.read())
        require_explainable(rt, req)
        ego = np.asarray([s.vector() for s in req.ego_states], np.float32)  # (history, 8)
        plan, queue_ms = await intake.run(req, mosaics, ego)
        return response_fields(plan, rt.model_info, rid, decode_ms=intake.decode_ms, queue_ms=queue_ms,
                               total_ms=intake.elapsed_ms())


@api.post("/v1/vehicles/{vehicle_id}/plan", response_model=schemas.VehiclePlanResponse,
          response_model_exclude_unset=True, tags=["plan"], responses={**_PLAN_ERRORS, **_answers(409)})
async def plan_vehicle(request: Request, vehicle_id: str = VEHICLE_ID, rt=Depends(get_runtime),
                       rid: str = Depends(request_id), timeout_ms: float | None = Depends(header_timeout_ms)):
    """Streaming at ~2 Hz: the 6 current images, the current ego state and the frame timestamp; the server
    keeps the vehicle's last 4 steps."""
    rt.require_serving()
    turn = rt.order.arrive(vehicle_id)  # this vehicle's frames reach its history in arrival order
    try:
        async with PlanIntake(request, rt, "stream", timeout_ms) as intake:
            req, frame = await intake.parse(_parse_step, await intake.read())
            require_explainable(rt, req)
            try:
                await turn.wait(intake.due - time.monotonic())
            except TimeoutError:
                raise DeadlineExpired(stage="queue") from None
            pending = rt.sessions.prepare(vehicle_id, req.timestamp, frame,
                                          np.asarray(req.ego_state.vector(), np.float32))  # 409, session_limit

            def commit():  # accepted by the queue: the frame enters the history, the next frame may go
                rt.sessions.commit(pending)
                turn.release()

            try:
                plan, queue_ms = await intake.run(req, pending.history.mosaics, pending.history.ego_states, commit)
            except BaseException:
                rt.sessions.finish(pending, served=False)
                raise
            rt.sessions.finish(pending, served=True)
            hist = pending.history
            out = response_fields(plan, rt.model_info, rid, decode_ms=intake.decode_ms, queue_ms=queue_ms,
                                  total_ms=intake.elapsed_ms())
    finally:
        turn.release()
    out.update(vehicle_id=vehicle_id, history_frames=hist.frames, history_padded=hist.padded,
               history_reset=hist.reset)
    return out


@api.post("/v1/imagine", response_model=schemas.ImagineResponse, response_model_exclude_unset=True, tags=["plan"],
          responses={200: {"description": "JSON; with Accept: multipart/form-data a multipart answer instead: the "
                           "part `response` (these fields but `frames`), then one image/png part per `{camera}_{t}`"},
                     **_PLAN_ERRORS, **_answers(404)})
async def imagine(request: Request, rt=Depends(get_runtime), rid: str = Depends(request_id),
                  timeout_ms: float | None = Depends(header_timeout_ms)):
    """The /v1/plan inputs (and `explain`) -> the plan and the six imagined future views of the two-branch model
    (the joint masked forward + the VAE decoder), PNG frames as base64 JSON or multipart parts. Served only with
    the `imagine` setting (off by default) and a two-branch checkpoint; 404 otherwise."""
    rt.require_serving()
    if not (rt.settings.imagine and rt.planner.imagines):
        raise NotFound("POST /v1/imagine is off: it needs the imagine setting (PLANNER_IMAGINE) and a two-branch "
                       "checkpoint")
    async with PlanIntake(request, rt, "plan", timeout_ms) as intake:
        req, mosaics = await intake.parse(_parse_history, await intake.read())
        require_explainable(rt, req)
        ego = np.asarray([s.vector() for s in req.ego_states], np.float32)  # (history, 8)
        plan, queue_ms = await intake.run(req, mosaics, ego, imagine=True)
        frames = await run_in_threadpool(png_frames, plan.future, rt.planner.cfg)
        out = response_fields(plan, rt.model_info, rid, decode_ms=intake.decode_ms, queue_ms=queue_ms,
                              total_ms=intake.elapsed_ms())
    out["timing_ms"]["vae_dec"] = plan.timing_ms["vae_dec"]
    out["future_trajectory"] = pose_list(plan.times, plan.future_poses)
    if "multipart/form-data" in request.headers.get("accept", ""):
        body, boundary = _multipart(out, frames)
        return Response(body, media_type=f"multipart/form-data; boundary={boundary}")
    out["frames"] = {k: base64.b64encode(v).decode() for k, v in frames.items()}
    return out


def _multipart(fields: dict, pngs: dict[str, bytes]) -> tuple[bytes, str]:
    """A multipart/form-data body: the JSON part `response`, then one image/png part per frame key."""
    boundary = secrets.token_hex(16)
    head = f'--{boundary}\r\nContent-Disposition: form-data; name="{{}}"{{}}\r\nContent-Type: {{}}\r\n\r\n'
    parts = [head.format("response", "", "application/json").encode() + json.dumps(fields).encode()]
    parts += [head.format(k, f'; filename="{k}.png"', "image/png").encode() + v for k, v in pngs.items()]
    return b"\r\n".join(parts) + f"\r\n--{boundary}--\r\n".encode(), boundary


@api.delete("/v1/vehicles/{vehicle_id}", status_code=204, tags=["plan"], responses=_answers(401, 404, 422))
async def end_session(vehicle_id: str = VEHICLE_ID, rt=Depends(get_runtime)):
    """End a vehicle's streaming session (its history is forgotten)."""
    if rt.sessions is None or not rt.sessions.end(vehicle_id):
        raise NotFound(f"no session for vehicle {vehicle_id!r}")
    return Response(status_code=204)


@api.get("/v1/model", tags=["model"], responses={200: {"model": schemas.ModelCard}, **_answers(401, 503)})
async def model(rt=Depends(get_runtime)):
    """The served checkpoint, its config summary and the execution settings."""
    return rt.describe()


# -- Open Inference Protocol v2 ------------------------------------------------------------------------

@api.get("/v2", tags=["model"], responses={200: {"model": schemas.ServerMetadata}, **_answers(401, protocol=True)})
async def server_metadata():
    """Open Inference Protocol server metadata; `extensions`: the Triton extensions served (triton.py)."""
    return {"name": "planner_service", "version": __version__, "extensions": triton.EXTENSIONS}


@probes.get("/v2/health/live", tags=["health"], responses={
    200: {"model": schemas.Live}, 503: {"model": schemas.Live, "description": "start-up failed"}})
async def live(rt=Depends(get_runtime)):
    if rt.status == "failed":
        return JSONResponse({"live": False, "status": rt.status}, status_code=503)
    return {"live": True}


@probes.get("/v2/health/ready", tags=["health"], responses={
    200: {"model": schemas.Ready},
    503: {"model": schemas.Ready, "description": "loading, warming, draining or failed"}})
async def ready(rt=Depends(get_runtime)):
    return JSONResponse({"ready": rt.ready, "status": rt.status}, status_code=200 if rt.ready else 503)


_STATS = {200: {"model": schemas.InferenceStatistics}, **_answers(401, 404, 503, protocol=True)}


@api.get("/v2/models/stats", tags=["model"], responses=_STATS)  # before /v2/models/{name}, which it would match
async def all_model_stats(rt=Depends(get_runtime)):
    """Triton's statistics extension: every model's (the one served)."""
    rt.require_serving()
    info = rt.model_info
    return {"model_stats": [triton.model_stats(info["name"], info["version"], rt.metrics)]}


_METADATA = {200: {"model": schemas.ModelMetadata}, **_answers(401, 404, 503, protocol=True)}


@api.get("/v2/models/{name}", tags=["model"], responses=_METADATA)
async def model_metadata(name: str, rt=Depends(get_runtime)):
    rt.require_model(name)
    cfg = rt.planner.cfg
    return {"name": name, "versions": [rt.model_info["version"]], "platform": "pytorch",
            "inputs": oip.metadata_inputs(cfg), "outputs": oip.metadata_outputs(cfg)}


@api.get("/v2/models/{name}/versions/{version}", tags=["model"], responses=_METADATA)
async def model_version_metadata(name: str, version: str, rt=Depends(get_runtime)):
    require_version(rt, name, version)
    return await model_metadata(name, rt)


_CONFIG = {200: {"model": schemas.ModelConfig}, **_answers(401, 404, 503, protocol=True)}


@api.get("/v2/models/{name}/config", tags=["model"], responses=_CONFIG)
async def model_config(name: str, rt=Depends(get_runtime)):
    """Triton's model configuration extension: the tensor specs."""
    rt.require_model(name)
    return triton.model_config(name, rt.planner.cfg)


@api.get("/v2/models/{name}/versions/{version}/config", tags=["model"], responses=_CONFIG)
async def model_version_config(name: str, version: str, rt=Depends(get_runtime)):
    require_version(rt, name, version)
    return triton.model_config(name, rt.planner.cfg)


@api.get("/v2/models/{name}/stats", tags=["model"], responses=_STATS)
async def model_stats(name: str, rt=Depends(get_runtime)):
    """Triton's statistics extension: counts and cumulative ns per stage (triton.py says what each holds)."""
    rt.require_model(name)
    return {"model_stats": [triton.model_stats(name, rt.model_info["version"], rt.metrics)]}


@api.get("/v2/models/{name}/versions/{version}/stats", tags=["model"], responses=_STATS)
async def model_version_stats(name: str, version: str, rt=Depends(get_runtime)):
    require_version(rt, name, version)
    return {"model_stats": [triton.model_stats(name, version, rt.metrics)]}


@api.post("/v2/repository/index", tags=["model"], responses={
    200: {"model": list[schemas.RepositoryModel]}, **_answers(400, 401, 413, 422, 503, protocol=True)})
async def repository_index(request: Request, rt=Depends(get_runtime)):
    """The model repository index: the served model (load and unload are not served)."""
    rt.require_serving()
    info = rt.model_info
    return triton.repository_index(info["name"], info["version"], rt.ready, await request.body())


_INFER = {200: {"model": schemas.InferResponse, "description": "JSON outputs, or the binary tensor extension when "
                "asked (application/octet-stream with Inference-Header-Content-Length)"},
          **_answers(400, 401, 404, 413, 415, 422, 503, protocol=True)}


@api.post("/v2/models/{name}/infer", tags=["inference"], responses=_INFER)
async def infer(name: str, request: Request, rt=Depends(get_runtime), rid: str = Depends(request_id),
                timeout_ms: float | None = Depends(header_timeout_ms)):
    """Open Inference Protocol inference: the /v1/plan planner, deadlines, admission and errors, as tensors."""
    rt.require_model(name)
    return await _infer(request, rt, rid, timeout_ms)


@api.post("/v2/models/{name}/versions/{version}/infer", tags=["inference"], responses=_INFER)
async def infer_version(name: str, version: str, request: Request, rt=Depends(get_runtime),
                        rid: str = Depends(request_id), timeout_ms: float | None = Depends(header_timeout_ms)):
    """Inference of the named version (the served one)."""
    require_version(rt, name, version)
    return await _infer(request, rt, rid, timeout_ms)


async def _infer(request: Request, rt, rid: str, timeout_ms: float | None) -> Response:
    header_length = request.headers.get(oip.HEADER_LENGTH)

    def parse(rt, content_type, body, stop=None):
        parsed = oip.parse_infer(content_type, header_length, body, rt.planner.cfg)
        del body
        if parsed.model_name is not None:  # KServe's client names the model in the body too: the same 404
            rt.require_model(parsed.model_name)
        try:
            mosaics = decode_frames(parsed.images, rt.planner.cfg, **decode_args(rt, stop))
        except InputError as exc:
            key = f"{exc.camera}_{exc.frame}" if exc.camera and exc.frame is not None else None
            raise _image_error(exc, key) from None
        parsed.images = None
        return parsed.request, (parsed, mosaics)

    async with PlanIntake(request, rt, "plan", timeout_ms) as intake:
        req, (parsed, mosaics) = await intake.parse(parse, await intake.read())
        require_explainable(rt, req)
        ego = np.asarray([s.vector() for s in req.ego_states], np.float32)  # (history, 8)
        plan, queue_ms = await intake.run(req, mosaics, ego)
        timing = response_fields(plan, rt.model_info, rid, decode_ms=intake.decode_ms, queue_ms=queue_ms,
                                 total_ms=intake.elapsed_ms())["timing_ms"]
    if parsed.id is None:
        parsed.id = rid
    body, headers = oip.infer_response(parsed, plan, rt.model_info, timing)
    return Response(body, headers=headers)


_READY = {200: {"model": schemas.ModelReady}, 503: {"model": schemas.ModelReady, "description": "not ready"},
          **_answers(401, 404, protocol=True)}


@api.get("/v2/models/{name}/ready", tags=["health"], responses=_READY)
async def model_ready(name: str, rt=Depends(get_runtime)):
    rt.require_model(name)
    return JSONResponse({"name": name, "ready": rt.ready}, status_code=200 if rt.ready else 503)


@api.get("/v2/models/{name}/versions/{version}/ready", tags=["health"], responses=_READY)
async def model_version_ready(name: str, version: str, rt=Depends(get_runtime)):
    require_version(rt, name, version)
    return JSONResponse({"name": name, "ready": rt.ready}, status_code=200 if rt.ready else 503)


def require_version(rt, name: str, version: str) -> None:
    """404 for another model or another version than the served one."""
    rt.require_model(name)
    served = rt.model_info["version"]
    if version != served:
        raise NotFound(f"unknown version {version!r} of model {name!r}; this server serves version {served!r}")


@api.get("/metrics", tags=["metrics"], response_class=PlainTextResponse, responses={
    200: {"description": "Prometheus text format 0.0.4", "content": {"text/plain": {"schema": {"type": "string"}}}},
    **_answers(401)})
async def metrics(rt=Depends(get_runtime)):
    """Prometheus metrics (the README lists every series)."""
    return Response(rt.metrics.render(), media_type="text/plain; version=0.0.4; charset=utf-8")


# -- documentation: behind the API's token unless `docs_public` --------------------------------------------

@docs.get("/openapi.json", include_in_schema=False)
async def openapi(request: Request):
    return request.app.openapi()


@docs.get("/docs", include_in_schema=False)
async def swagger_ui(request: Request):
    return get_swagger_ui_html(openapi_url="/openapi.json", title=f"{request.app.title} - Swagger UI",
                               swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
                               swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
                               swagger_favicon_url=f"{DOCS_ASSETS}/favicon.png")


@docs.get("/redoc", include_in_schema=False)
async def redoc(request: Request):
    return get_redoc_html(openapi_url="/openapi.json", title=f"{request.app.title} - ReDoc",
                          redoc_js_url=f"{DOCS_ASSETS}/redoc.standalone.js",
                          redoc_favicon_url=f"{DOCS_ASSETS}/favicon.png", with_google_fonts=False)


@docs.get(DOCS_ASSETS + "/{asset}", include_in_schema=False)
async def docs_asset(asset: str):
    """Swagger UI's and ReDoc's files from the installed package (fastapi-offline), never a CDN: /docs works
    air-gapped. Only the files the pages name."""
    media_type = _DOCS_FILES.get(asset)
    if media_type is None:
        raise NotFound(f"no documentation asset {asset!r}")
    return FileResponse(files("fastapi_offline").joinpath("static", asset), media_type=media_type,
                        headers={"Cache-Control": "public, max-age=86400"})


# -- shared steps ---------------------------------------------------------------------------------------

def _split(rt, content_type: str, body: bytes, multipart_model, json_model):
    st = rt.settings
    return split_body(content_type, body, multipart_model, json_model, max_parts=st.max_parts,
                      max_part_header_bytes=st.max_part_header_bytes)


def decode_args(rt, stop) -> dict:
    st = rt.settings
    return {"fast": st.fast_decode, "pool": rt.decode_pool, "stop": stop,
            "limits": DecodeLimits(st.max_image_decoded_bytes, st.max_request_decoded_bytes)}


def _parse_history(rt, content_type: str, body: bytes, stop=None):
    """Parse-thread part of /v1/plan: body -> (PlanRequest, mosaics (history, H, mosaic_w, 3) uint8)."""
    req, images = _split(rt, content_type, body, schemas.PlanRequest, schemas.PlanRequestJSON)
    del body
    cfg = rt.planner.cfg
    if len(req.ego_states) != cfg.history:
        raise InvalidInput(f"ego_states must hold {cfg.history} states (oldest first), got {len(req.ego_states)}",
                           field="ego_states")
    try:
        return req, decode_frames(images, cfg, **decode_args(rt, stop))
    except InputError as exc:
        key = f"{exc.camera}_{exc.frame}" if exc.camera and exc.frame is not None else None
        raise _image_error(exc, key) from None


def _parse_step(rt, content_type: str, body: bytes, stop=None):
    """Parse-thread part of streaming: body -> (VehicleFrame, mosaic (H, mosaic_w, 3) uint8)."""
    req, images = _split(rt, content_type, body, schemas.VehicleFrame, schemas.VehicleFrameJSON)
    del body
    try:
        return req, decode_camera_set(images, rt.planner.cfg, **decode_args(rt, stop))
    except InputError as exc:
        raise _image_error(exc, exc.camera) from None


def require_explainable(rt, req) -> None:
    """400 where a request asks to explain (`explain`, OIP's `attention` output) and the engine cannot."""
    if req.explain and not rt.planner.explains:
        raise MalformedRequest(f"explain needs the eager engine; this server runs engine {rt.planner.engine.mode!r}",
                               code="explain_unsupported", field="explain")


def _image_error(exc: InputError, field: str | None):
    """preprocess.InputError -> 400/422 keeping its code, naming the image part, camera and frame."""
    cls = MalformedRequest if exc.code in _MALFORMED_IMAGE else InvalidInput
    return cls(str(exc), code=exc.code, field=field, camera=exc.camera, frame=exc.frame)
