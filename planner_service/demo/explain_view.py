"""The six attention shares of a plan (`explain`) drawn into a `drive` panel: a bar under each camera view and a small
bar chart on the bird's-eye view.

A camera's share is the action tokens' attention mass on its tokens, summed over its reference latent frames and
averaged over the Euler steps (the answer's `attention`, `planner_service.explain`). The bars are drawn on a common
scale, the largest share filling its bar, so the camera the plan read most stands out; the chart's labels give the
values. What it does not know: HTTP, the model; it reads the answer's `attention` as the client returns it.
"""

from __future__ import annotations

import cv2
import numpy as np

from planner_service.explain import camera_totals

# `drive.panel`'s layout: the views in a 2 x 3 grid, the bird's-eye view at the right
GRID = (("front_left", "front", "front_right"), ("rear_left", "rear", "rear_right"))
BAR_COLOR = (255, 210, 60)
BAR_H = 6  # pixels of the bar under each view
CHART_W, CHART_ROW = 118, 12  # the bird's-eye chart's width and row height
SHORT = {"front_left": "FL", "front": "F", "front_right": "FR", "rear_right": "RR", "rear": "R", "rear_left": "RL"}


def draw_shares(panel: np.ndarray, attention, tile_w: int, tile_h: int) -> None:
    """In place: under each view tile of `panel` a bar as long as its camera's share (scaled to the largest), and
    on the bird's-eye view (right of the grid) a bar chart with the six values."""
    shares = camera_totals(attention if isinstance(attention, dict) else attention.model_dump())
    top = max(shares.values()) or 1.0
    for r, row in enumerate(GRID):
        for c, cam in enumerate(row):
            x0, y1 = c * tile_w, (r + 1) * tile_h
            cv2.rectangle(panel, (x0, y1 - BAR_H), (x0 + tile_w - 1, y1 - 1), (30, 30, 30), -1)
            cv2.rectangle(panel, (x0, y1 - BAR_H), (x0 + int(shares[cam] / top * (tile_w - 1)), y1 - 1), BAR_COLOR, -1)
    bx = panel.shape[1] - CHART_W - 4  # the bird's-eye view's upper right corner
    by = 46
    cv2.rectangle(panel, (bx - 2, by - 12), (bx + CHART_W, by + CHART_ROW * len(shares) + 2), (30, 30, 30), -1)
    cv2.putText(panel, "attention", (bx, by - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    for i, (cam, share) in enumerate(shares.items()):
        y = by + CHART_ROW * i + 2
        cv2.putText(panel, SHORT.get(cam, cam[:2]), (bx, y + 8), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (255, 255, 255), 1,
                    cv2.LINE_AA)
        cv2.rectangle(panel, (bx + 18, y), (bx + 18 + int(share / top * 60), y + CHART_ROW - 3), BAR_COLOR, -1)
        cv2.putText(panel, f"{share:.2f}", (bx + 82, y + 8), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (255, 255, 255), 1,
                    cv2.LINE_AA)
