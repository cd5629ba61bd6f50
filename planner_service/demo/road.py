"""The demo world's roads: a centreline from piecewise-constant curvature, its lanes, and Frenet coordinates.

A centreline sampled every `DS` metres of arc length from piecewise-constant curvature segments (straight, arcs,
S-curves; |curvature| <= `MAX_CURVATURE`, with 10 m linear transitions between segments, `random_road`), 2 or 3
lanes of `LANE_WIDTH`, a curb and a verge either side. Frenet coordinates (s along the centreline, d to the left of
it) place every vehicle; lane i (0 = rightmost) is centred at `Road.lane_offset(i)`. Units: metres, radians.
"""

from __future__ import annotations

import math

import numpy as np

DS = 0.5  # centreline sampling, metres
LANE_WIDTH = 3.5
CURB_WIDTH = 0.3
VERGE_WIDTH = 4.0
MAX_CURVATURE = 1.0 / 30.0


class Road:
    """A centreline from piecewise-constant curvature, sampled every DS metres: s, x, y, heading, curvature."""

    def __init__(self, curvature: np.ndarray, lanes: int, x0: float = 0.0, y0: float = 0.0, heading0: float = 0.0):
        self.k = np.asarray(curvature, dtype=np.float64)
        self.lanes = int(lanes)
        n = len(self.k)
        self.s = np.arange(n) * DS
        self.heading = heading0 + np.concatenate([[0.0], np.cumsum(self.k[:-1] * DS)])
        mid = self.heading + 0.5 * self.k * DS  # midpoint rule for the position
        self.x = x0 + np.concatenate([[0.0], np.cumsum(np.cos(mid[:-1]) * DS)])
        self.y = y0 + np.concatenate([[0.0], np.cumsum(np.sin(mid[:-1]) * DS)])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def half_width(self) -> float:
        return self.lanes * LANE_WIDTH / 2

    def lane_offset(self, lane) -> np.ndarray | float:
        return (np.asarray(lane) - (self.lanes - 1) / 2) * LANE_WIDTH

    def lane_of(self, d) -> np.ndarray | int:
        return np.clip(np.round(np.asarray(d) / LANE_WIDTH + (self.lanes - 1) / 2), 0, self.lanes - 1).astype(int)

    def _interp(self, s, arr):
        return np.interp(s, self.s, arr)

    def curvature_at(self, s):
        return self._interp(s, self.k)

    def to_world(self, s, d) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frenet (s, d) -> world x, y and the centreline heading there (arrays broadcast)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0, self.length)
        i = np.minimum((s / DS).astype(int), len(self.s) - 2)
        u = s / DS - i
        th0 = self.heading[i]
        # exact arc from sample i over u*DS with curvature k[i]
        k = self.k[i]
        ds = u * DS
        th = th0 + k * ds
        small = np.abs(k) < 1e-9
        kk = np.where(small, 1.0, k)
        dx = np.where(small, ds * np.cos(th0), (np.sin(th) - np.sin(th0)) / kk)
        dy = np.where(small, ds * np.sin(th0), (np.cos(th0) - np.cos(th)) / kk)
        cx, cy = self.x[i] + dx, self.y[i] + dy
        d = np.asarray(d, dtype=np.float64)
        return cx - d * np.sin(th), cy + d * np.cos(th), th

    def to_frenet(self, x: float, y: float, s_guess: float, window: float = 25.0) -> tuple[float, float]:
        """World point -> (s, d) near s_guess (local search: the road never comes back within `window`)."""
        lo = max(0, int((s_guess - window) / DS))
        hi = min(len(self.s), int((s_guess + window) / DS) + 2)
        dx, dy = x - self.x[lo:hi], y - self.y[lo:hi]
        j = int(np.argmin(dx * dx + dy * dy))
        i = lo + j
        th = self.heading[i]
        along = dx[j] * math.cos(th) + dy[j] * math.sin(th)
        s = float(np.clip(self.s[i] + along, 0, self.length))
        px, py, th_s = self.to_world(s, 0.0)
        d = -(x - float(px)) * math.sin(float(th_s)) + (y - float(py)) * math.cos(float(th_s))
        return s, float(d)


def random_road(rng: np.random.Generator, length: float = 700.0) -> Road:
    """Straight, arcs and S-curves with 10 m curvature ramps, starting with 60 m of straight road."""
    k: list[float] = [0.0] * int(60 / DS)
    while len(k) * DS < length:
        kind = rng.choice(["straight", "arc", "s"], p=[0.3, 0.4, 0.3])
        prev = k[-1]
        if kind == "straight":
            segs = [(0.0, rng.uniform(30, 100))]
        elif kind == "arc":
            segs = [(rng.choice([-1, 1]) * rng.uniform(1 / 200, MAX_CURVATURE), rng.uniform(30, 90))]
        else:
            c = rng.choice([-1, 1]) * rng.uniform(1 / 120, MAX_CURVATURE)
            segs = [(c, rng.uniform(25, 60)), (-c, rng.uniform(25, 60))]
        for c, seg_len in segs:
            ramp = int(10 / DS)
            k.extend(np.linspace(prev, c, ramp + 1)[1:].tolist())
            k.extend([c] * int(seg_len / DS))
            prev = c
    lanes = int(rng.choice([2, 3]))
    return Road(np.array(k[: int(length / DS)]), lanes, heading0=float(rng.uniform(-math.pi, math.pi)))
