"""The pictures of `planner-service imagine`: the real future (when the demo world gives it) above the imagined one,
beside a bird's-eye view of the plan.

`frame_panel` is one future frame: the real mosaic row (or a grey row saying there is none), the imagined row below,
the views labelled, and the bird's-eye view at the right (ego rear axle at the bottom centre, forward up, left left,
the deployed plan in blue, the joint path's own plan in orange, the expert's future in green where known).
`write_pictures` writes the GIF (every future frame) and the PNG strip (every second future frame, top to bottom).
Pillow writes the GIF (the `demo` extra); OpenCV draws.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

BEV_H = 240  # pixels
BEV_SCALE = 4.0  # pixels per metre
PLAN_COLOR = (60, 140, 255)
JOINT_COLOR = (255, 150, 40)
EXPERT_COLOR = (60, 230, 60)
TEXT_COLOR = (255, 255, 255)


def _text(img: np.ndarray, text: str, org: tuple[int, int]) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, TEXT_COLOR, 1, cv2.LINE_AA)


def bird_eye(height: int, paths: list[tuple[str, np.ndarray, tuple[int, int, int]]]) -> np.ndarray:
    """uint8 RGB (height, height, 3): each named (K, 3) ego-frame path (x forward, y left, metres) as a polyline."""
    img = np.full((height, height, 3), 60, np.uint8)
    cx, cy = height / 2, height - 16
    for m in range(0, int(cy / BEV_SCALE), 10):  # a line every 10 m ahead
        y = int(cy - m * BEV_SCALE)
        cv2.line(img, (0, y), (height, y), (80, 80, 80), 1)
    cv2.rectangle(img, (int(cx - 4), int(cy - 8)), (int(cx + 4), int(cy + 8)), (250, 130, 0), -1)
    for i, (name, path, color) in enumerate(paths):
        pts = np.stack([cx - path[:, 1] * BEV_SCALE, cy - path[:, 0] * BEV_SCALE], -1)
        pts = np.concatenate([[[cx, cy]], pts])
        width = 5 if i == 0 else 2  # the first path under the others: two equal plans both show
        cv2.polylines(img, [np.round(pts * 8).astype(np.int32)], False, color, width, cv2.LINE_AA, shift=3)
        cv2.line(img, (6, 12 + 14 * i), (24, 12 + 14 * i), color, 2)
        _text(img, name, (28, 16 + 14 * i))
    return img


def _row(mosaic: np.ndarray | None, width: int, height: int, label: str, cameras) -> np.ndarray:
    if mosaic is None:
        row = np.full((height, width, 3), 40, np.uint8)
        _text(row, "no real future for these inputs", (8, height // 2))
    else:
        row = cv2.resize(mosaic, (width, height), interpolation=cv2.INTER_AREA)
        for c, cam in enumerate(cameras):
            _text(row, cam, (c * width // len(cameras) + 4, height - 6))
    _text(row, label, (4, 14))
    return row


def frame_panel(t: int, real: np.ndarray | None, imagined: np.ndarray, bev: np.ndarray, cameras,
                dt: float) -> np.ndarray:
    """Future frame t: real (view_h, mosaic_w, 3) or None above imagined, bev (H, H, 3) at the right."""
    h = bev.shape[0] // 2
    w = int(round(imagined.shape[1] * h / imagined.shape[0]))
    left = np.concatenate([_row(real, w, h, f"real +{(t + 1) * dt:.1f} s", cameras),
                           _row(imagined, w, h, f"imagined +{(t + 1) * dt:.1f} s", cameras)])
    return np.concatenate([left, bev], axis=1)


def write_pictures(out: Path, name: str, imagined: np.ndarray, real: np.ndarray | None,
                   paths: list[tuple[str, np.ndarray, tuple[int, int, int]]], cameras, dt: float) -> list[Path]:
    """`name`.gif (every future frame) and `name`.png (every second one, stacked) under out; returns the paths."""
    from PIL import Image  # the `demo` extra

    bev = bird_eye(BEV_H, paths)
    panels = [frame_panel(t, None if real is None else real[t], imagined[t], bev, cameras, dt)
              for t in range(len(imagined))]
    out.mkdir(parents=True, exist_ok=True)
    gif, png = out / f"{name}.gif", out / f"{name}.png"
    frames = [Image.fromarray(p) for p in panels]
    frames[0].save(gif, save_all=True, append_images=frames[1:], duration=int(dt * 1000), loop=0)
    Image.fromarray(np.concatenate(panels[1::2])).save(png)
    return [gif, png]
