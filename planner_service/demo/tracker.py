"""The demo's plan follower: the controller that drives the ego along a planned trajectory between plans.

Pure pursuit on the planned path at a speed-dependent look-ahead for the curvature, and the acceleration that covers
the first planned step's distance in one 0.5 s tick, within the world's limits (`world.A_MIN`, `world.A_MAX`). The
closed-loop evaluation and the `drive` client both steer with it. Units: metres, seconds; plans in the current
rear-axle frame (x forward, y left, heading).
"""

from __future__ import annotations

import numpy as np

from planner_service.demo.world import A_MAX, A_MIN, FRAME_DT


def tracker(plan_poses: np.ndarray, v: float) -> tuple[float, float]:
    """(curvature, acceleration) that follow a plan (12, 3) in the current frame for the next 0.5 s: pure
    pursuit on the planned polyline at a speed-dependent look-ahead, acceleration to cover the first
    planned step's distance in 0.5 s."""
    pts = np.concatenate([[[0.0, 0.0]], plan_poses[:, :2]])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    look = float(np.clip(0.9 * v + 3.0, 4.0, 16.0))
    if cum[-1] < 0.5:
        return 0.0, A_MIN
    look = min(look, float(cum[-1]))
    x = float(np.interp(look, cum, pts[:, 0]))
    y = float(np.interp(look, cum, pts[:, 1]))
    kappa = 2 * y / max(x * x + y * y, 1e-6)
    d1 = float(cum[1])
    a = 2 * (d1 - v * FRAME_DT) / FRAME_DT ** 2
    return kappa, float(np.clip(a, A_MIN, A_MAX))
