"""One plan without a server (`planner-service plan`): the request and response shapes of POST /v1/plan.

It reads 24 image files named `{camera}_{t}.jpg|png` from a folder (or draws synthetic ones), takes the
request JSON (or an 8 m/s straight-ahead history), plans once and returns the response model. Optionally it
writes the images and `request.json` it used, so the same input can be posted with curl. The answer is shaped
by `planner_service.responses`, as the server's is; nothing here imports the server.
"""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import numpy as np

from planner_service.preprocess import decode_frames
from planner_service.responses import model_info, response_fields
from planner_service.samples import sample_ego_states, sample_images
from planner_service.schemas import PlanRequest, PlanResponse

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def read_images(folder: str | Path) -> dict[str, bytes]:
    """{stem: bytes} of the JPEG/PNG files in folder; decode_frames checks the key set."""
    return {p.stem: p.read_bytes() for p in sorted(Path(folder).iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES}


def plan_offline(planner, images: dict[str, bytes] | None = None, request: PlanRequest | None = None,
                 seed: int | None = None, save_to: str | Path | None = None) -> PlanResponse:
    cfg = planner.cfg
    images = images if images is not None else sample_images(history=cfg.history, cameras=cfg.cameras, seed=seed or 0)
    request = request or PlanRequest(ego_states=sample_ego_states(cfg.history))
    seed = seed if seed is not None else request.seed if request.seed is not None else 0
    if save_to is not None:  # the request as planned, seed included, so a server answers the same trajectory
        out = Path(save_to)
        out.mkdir(parents=True, exist_ok=True)
        for key, data in images.items():
            (out / f"{key}.jpg").write_bytes(data)
        saved = request.model_copy(update={"seed": seed})
        (out / "request.json").write_text(saved.model_dump_json(exclude_none=True) + "\n")
    t0 = time.perf_counter()
    mosaics = decode_frames(images, cfg)  # (history, H, mosaic_w, 3)
    decode_ms = (time.perf_counter() - t0) * 1e3
    ego = np.asarray([[s.vector() for s in request.ego_states]], np.float32)  # (1, history, 8)
    plan = planner.plan(mosaics[None], ego, [seed])[0]
    total = (time.perf_counter() - t0) * 1e3
    fields = response_fields(plan, model_info(planner.card()), uuid.uuid4().hex, decode_ms, 0.0, total)
    return PlanResponse.model_validate(fields)
