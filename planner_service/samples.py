"""Synthetic samples shared by the client, the CLI and the benchmarks: camera JPEGs of a drawn road scene and a
plausible ego-state history, in the request formats of the API (images keyed `{camera}_{t}`, ego states as
the JSON objects of `schemas.EgoState`).

What it does not know: the model, torch, HTTP. Model-level random tensors are `PlannerConfig.dummy_inputs`.
Units: pixels for images; m/s and m/s^2 in the rear-axle frame (x forward, y left) for ego states.
"""

from __future__ import annotations

from collections.abc import Sequence

from planner_service.config import CAMERAS


def sample_images(width: int = 1920, height: int = 1080, history: int = 4, cameras: Sequence[str] = CAMERAS,
                  seed: int = 0, quality: int = 90, per_frame: bool = True) -> dict[str, bytes]:
    """Synthetic camera JPEGs of a drawn road scene (sky, road, lane marks moving frame to frame, texture),
    keyed `{camera}_{t}` (or by camera alone with per_frame=False, one time step); full HD at quality 90 is
    about 250 KB a frame, like a real camera JPEG. For examples, tests and the load benchmark."""
    import cv2  # heavy, and only for drawing: the light client imports this module for `sample_ego_states`
    import numpy as np

    rng = np.random.default_rng(seed)
    out = {}
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    horizon = height * 0.45
    sky = np.stack([200 - 80 * yy / horizon, 170 - 40 * yy / horizon, 120 + 0 * yy], -1)  # BGR
    ground = np.stack([70 + 30 * (yy - horizon) / height] * 3, -1)
    base = np.where((yy < horizon)[..., None], sky, ground)
    for ci, cam in enumerate(cameras):
        scene = base + rng.normal(0, 4, (height, width, 3))  # texture: sensor noise and asphalt grain
        for t in range(history if per_frame else 1):
            img = scene.copy()
            half = (yy - horizon) / (height - horizon) * width * 0.45  # road half-width grows towards the camera
            road = (yy > horizon) & (np.abs(xx - width / 2) < half)
            img[road] = img[road] * 0.6 + 20
            phase = (t * 0.25 + ci * 0.1) % 1.0  # lane dashes move between frames
            dash = (np.sqrt(np.clip((yy - horizon) / (height - horizon), 0, 1)) * 6 + phase) % 1.0 < 0.5
            lane = road & (np.abs(xx - width / 2) < 4 + half * 0.02) & dash
            img[lane] = 235
            ok, buf = cv2.imencode(".jpg", np.clip(img, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, quality])
            out[f"{cam}_{t}" if per_frame else cam] = buf.tobytes()
    return out


def sample_ego_states(history: int = 4, speed: float = 8.0, command: str = "straight") -> list[dict]:
    """A plausible ego-state history: constant speed straight ahead, oldest first."""
    return [{"command": command, "velocity": [speed, 0.0], "acceleration": [0.0, 0.0]} for _ in range(history)]
