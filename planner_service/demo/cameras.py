"""The six-camera rig and a numpy/OpenCV renderer of the demo world, at any image size.

Rig (the paper's order and rough layout): front (yaw 0), front_left / front_right (+-55 deg), rear_left /
rear_right (+-110 deg), rear (180 deg); yaw counter-clockwise from the ego's x axis (forward), cameras level,
1.6 m above the ground, mounted on the roof around the rear axle. Each camera is a pinhole with a 70 deg
horizontal field of view on a 1920x1080 sensor. Rendered at the planner's view size (448x224), the
intrinsics are those of the 1920x1080 image after the service's resize-to-cover and centre crop
(`planner_service.preprocess`), so a view rendered small and a JPEG rendered large look the same to the model.

Camera frame: x right, y down, z along the optical axis; pixel u = cx + f x / z, v = cy + f y / z, with (cx, cy)
the image centre in continuous pixel coordinates (pixel i covers [i, i + 1)).

Image paths (`Mosaics`): "service", the default everywhere (training data, `eval-demo`), renders each view at the
rig's 1920x1080, JPEG-encodes it as `drive` sends it and builds the mosaic with the service's own decode, resize
and crop (`planner_service.preprocess.decode_camera_set`, its default fast decode), so the model is trained and
evaluated on the pixels a client's request gives it; "direct" renders straight at the view size (about 5x
cheaper, 14 against 69 ms a six-view mosaic, but 3.4 of 255 off on average and 13% of the values more than 8 off
the service's pixels; the embedded default's ADE at 4 s is 0.6 m worse on the service's:
benchmarks/results/experiments/demo-image-path-cpu.md), the path the checkpoints before it were trained on.

Rendering: flat ground (grass) below the horizon and sky above; the road as ground quads (asphalt, curbs,
verges, solid edge lines and dashed lane lines) clipped at the near plane and filled with `cv2.fillPoly`;
other vehicles as the convex hulls of their boxes, far to near. Output is uint8 RGB.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from planner_service.config import CAMERAS, require
from planner_service.demo import IMAGE_PATHS
from planner_service.demo.road import CURB_WIDTH, LANE_WIDTH, VERGE_WIDTH, Road
from planner_service.demo.world import CAR_HEIGHT, CAR_LENGTH, CAR_WIDTH, REAR_OVERHANG, Frame
from planner_service.preprocess import decode_camera_set

SENSOR_W, SENSOR_H = 1920, 1080
HFOV_DEG = 70.0
NEAR = 0.3  # metres: the near clipping plane
BEHIND, AHEAD = 70.0, 110.0  # metres of road drawn around the ego
STRIP = 2.0  # metres per road quad
SHIFT = 3  # fillPoly sub-pixel bits
JPEG_QUALITY = 90  # the rig's (and `drive`'s) JPEG encoding

# name: (x, y, z, yaw deg) in the ego's rear-axle frame (x forward, y left, z up)
RIG: dict[str, tuple[float, float, float, float]] = {
    "front": (1.6, 0.0, 1.6, 0.0),
    "front_left": (1.4, 0.6, 1.6, 55.0),
    "front_right": (1.4, -0.6, 1.6, -55.0),
    "rear_left": (0.2, 0.7, 1.6, 110.0),
    "rear_right": (0.2, -0.7, 1.6, -110.0),
    "rear": (-0.6, 0.0, 1.6, 180.0),
}

SKY_TOP, SKY_HORIZON = np.array([70, 120, 200]), np.array([180, 205, 230])
GRASS = (70, 110, 55)
VERGE = (110, 120, 80)
ASPHALT = (80, 80, 84)
CURB = (185, 185, 180)
MARK = (240, 240, 235)


@dataclass(frozen=True)
class Camera:
    name: str
    position: tuple[float, float, float]
    yaw: float  # radians
    width: int
    height: int
    f: float
    cx: float
    cy: float

    def to_camera(self, p: np.ndarray) -> np.ndarray:
        """Ego-frame points (..., 3) -> camera frame (..., 3): x right, y down, z forward."""
        r = p - np.asarray(self.position)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        fwd = c * r[..., 0] + s * r[..., 1]
        left = -s * r[..., 0] + c * r[..., 1]
        return np.stack([-left, -r[..., 2], fwd], -1)

    def project(self, pc: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) with z > 0 -> pixels (..., 2)."""
        z = pc[..., 2]
        return np.stack([self.cx + self.f * pc[..., 0] / z, self.cy + self.f * pc[..., 1] / z], -1)


def rig(width: int = SENSOR_W, height: int = SENSOR_H, view: tuple[int, int, int, int] | None = None,
        cameras=CAMERAS) -> list[Camera]:
    """The cameras at an image size. `view=(view_w, view_h, resize_w, resize_h)` gives the intrinsics of the
    service's crop of a 1920x1080 image (resize to cover, centre crop); otherwise the sensor scaled to size."""
    f_sensor = SENSOR_W / 2 / math.tan(math.radians(HFOV_DEG) / 2)
    if view is not None:
        vw, vh, rw, rh = view
        scale = max(rw / SENSOR_W, rh / SENSOR_H)
        nw, nh = max(rw, round(SENSOR_W * scale)), max(rh, round(SENSOR_H * scale))
        f = f_sensor * nw / SENSOR_W
        cx = SENSOR_W / 2 * nw / SENSOR_W - (nw - vw) // 2
        cy = SENSOR_H / 2 * nh / SENSOR_H - (nh - vh) // 2
        width, height = vw, vh
    else:
        f = f_sensor * width / SENSOR_W
        cx, cy = width / 2, height / 2
    return [Camera(n, RIG[n][:3], math.radians(RIG[n][3]), width, height, f, cx, cy) for n in cameras]


def view_rig(cfg) -> list[Camera]:
    """The rig at a planner config's view size, in its camera order (the mosaic's)."""
    return rig(view=(cfg.view_width, cfg.view_height, cfg.resize_width, cfg.resize_height), cameras=cfg.cameras)


class Scene:
    """Road geometry as ground quads in the world frame, built once per road, sliced per frame."""

    def __init__(self, road: Road):
        self.road = road
        s = np.arange(0.0, road.length - STRIP, STRIP)
        self.s0 = s
        h = road.half_width
        bands = [  # (d_lo, d_hi, color) over each strip
            (-h - CURB_WIDTH - VERGE_WIDTH, -h - CURB_WIDTH, VERGE), (h + CURB_WIDTH, h + CURB_WIDTH + VERGE_WIDTH, VERGE),
            (-h - CURB_WIDTH, -h, CURB), (h, h + CURB_WIDTH, CURB), (-h, h, ASPHALT),
            (-h + 0.15, -h + 0.30, MARK), (h - 0.30, h - 0.15, MARK),  # solid edge lines
        ]
        self.layers = []
        for lo, hi, color in bands:
            self.layers.append((color, self._quads(s, s + STRIP, lo, hi)))
        # dashed lane lines: 3 m on, 6 m off
        dash = np.arange(0.0, road.length - 3.0, 9.0)
        for i in range(1, road.lanes):
            d = -h + i * LANE_WIDTH
            self.layers.append((MARK, self._quads(dash, dash + 3.0, d - 0.07, d + 0.07)))

    def _quads(self, s_lo, s_hi, d_lo, d_hi) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4, 2) world corners of the quads [s_lo, s_hi] x [d_lo, d_hi], and their start s."""
        pts = []
        for s, d in ((s_lo, d_lo), (s_hi, d_lo), (s_hi, d_hi), (s_lo, d_hi)):
            x, y, _ = self.road.to_world(s, np.full_like(s, d))
            pts.append(np.stack([x, y], -1))
        return np.stack(pts, 1), np.asarray(s_lo)


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (K, 3) against z >= NEAR."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            u = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + u * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def _background(cam: Camera) -> np.ndarray:
    img = np.empty((cam.height, cam.width, 3), np.uint8)
    horizon = int(np.clip(math.ceil(cam.cy), 0, cam.height))
    u = np.linspace(0.0, 1.0, max(horizon, 1))[:, None]
    img[:horizon] = (SKY_TOP * (1 - u) + SKY_HORIZON * u).astype(np.uint8)[:, None, :]
    img[horizon:] = GRASS
    return img


_BACKGROUNDS: dict[Camera, np.ndarray] = {}


def render_views(frame: Frame, scene: Scene, cams: list[Camera], blank: set[str] = frozenset()) -> list[np.ndarray]:
    """One uint8 RGB image per camera of the world at `frame`, seen from the ego. Cameras in `blank` are black."""
    ex, ey, eh = frame.ego
    c, s = math.cos(eh), math.sin(eh)

    def to_ego(xy: np.ndarray) -> np.ndarray:  # world (..., 2) -> ego frame (..., 3) on the ground
        dx, dy = xy[..., 0] - ex, xy[..., 1] - ey
        return np.stack([c * dx + s * dy, -s * dx + c * dy, np.zeros_like(dx)], -1)

    layers = []
    for color, (quads, s_lo) in scene.layers:
        keep = (s_lo > frame.s - BEHIND) & (s_lo < frame.s + AHEAD)
        layers.append((color, to_ego(quads[keep])))
    boxes = []
    if len(frame.cars):
        order = np.argsort(-np.hypot(frame.cars[:, 0] - ex, frame.cars[:, 1] - ey))
        lx = np.array([-REAR_OVERHANG, CAR_LENGTH - REAR_OVERHANG])
        ly = np.array([-CAR_WIDTH / 2, CAR_WIDTH / 2])
        for i in order:
            x, y, th = frame.cars[i]
            cc, ss = math.cos(th), math.sin(th)
            gx, gy = np.meshgrid(lx, ly, indexing="ij")
            wx, wy = x + cc * gx - ss * gy, y + ss * gx + cc * gy
            base = to_ego(np.stack([wx, wy], -1).reshape(-1, 2))  # (4, 3)
            body = np.concatenate([base + [0, 0, 0.3], base + [0, 0, CAR_HEIGHT]])
            glass = np.concatenate([base * [1, 1, 0] + [0, 0, 1.05], base + [0, 0, CAR_HEIGHT - 0.05]])
            centre = base.mean(0, keepdims=True)
            glass = centre + (glass - centre) * [0.85, 0.92, 1.0]
            boxes.append((tuple(int(v) for v in frame.colors[i]), body, glass))
    out = []
    for cam in cams:
        if cam.name in blank:
            out.append(np.zeros((cam.height, cam.width, 3), np.uint8))
            continue
        if cam not in _BACKGROUNDS:
            _BACKGROUNDS[cam] = _background(cam)
        img = _BACKGROUNDS[cam].copy()
        for color, q in layers:
            pc = cam.to_camera(q)  # (N, 4, 3)
            z = pc[..., 2]
            front = (z >= NEAR).all(1)
            polys = list(np.round(cam.project(pc[front]) * (1 << SHIFT)).astype(np.int32))
            for k in np.nonzero(~front & (z >= NEAR).any(1))[0]:
                p = _clip_near(pc[k])
                if len(p) >= 3:
                    polys.append(np.round(cam.project(p) * (1 << SHIFT)).astype(np.int32))
            if polys:
                cv2.fillPoly(img, polys, color, lineType=cv2.LINE_8, shift=SHIFT)
        for color, body, glass in boxes:
            pb = cam.to_camera(body)
            if (pb[:, 2] < NEAR).any():
                continue
            hull = cv2.convexHull(np.round(cam.project(pb) * (1 << SHIFT)).astype(np.int32))
            cv2.fillPoly(img, [hull], color, lineType=cv2.LINE_8, shift=SHIFT)
            cv2.polylines(img, [hull], True, (20, 20, 20), 1, lineType=cv2.LINE_8, shift=SHIFT)
            pg = cam.to_camera(glass)
            hull = cv2.convexHull(np.round(cam.project(pg) * (1 << SHIFT)).astype(np.int32))
            cv2.fillPoly(img, [hull], (35, 45, 60), lineType=cv2.LINE_8, shift=SHIFT)
        out.append(img)
    return out


def render_mosaic(frame: Frame, scene: Scene, cams: list[Camera], blank: set[str] = frozenset()) -> np.ndarray:
    """The views side by side in the rig's (the config's) camera order: uint8 (H, len(cams) * W, 3) RGB."""
    return np.concatenate(render_views(frame, scene, cams, blank), axis=1)


def jpeg_views(frame: Frame, scene: Scene, cams: list[Camera], quality: int = JPEG_QUALITY,
               blank: set[str] = frozenset()) -> dict[str, bytes]:
    """JPEG bytes per camera (rendered at the cameras' size, e.g. 1920x1080 for the service)."""
    out = {}
    for cam, img in zip(cams, render_views(frame, scene, cams, blank)):
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        out[cam.name] = buf.tobytes()
    return out


class Mosaics:
    """A planner config's mosaic of the world at a frame, by one of `IMAGE_PATHS`: "service" (the rig's
    1920x1080 JPEGs through the service's decode, resize and crop) or "direct" (rendered at the view size)."""

    def __init__(self, cfg, path: str = "service"):
        require(path in IMAGE_PATHS, f"image path {path!r} is not one of {IMAGE_PATHS}")
        self.cfg, self.path = cfg, path
        self.cams = rig(cameras=cfg.cameras) if path == "service" else view_rig(cfg)

    def __call__(self, frame: Frame, scene: Scene, blank: set[str] = frozenset()) -> np.ndarray:
        """uint8 (view_h, mosaic_w, 3) RGB, views in the config's camera order; cameras in `blank` black."""
        if self.path == "direct":
            return render_mosaic(frame, scene, self.cams, blank)
        return decode_camera_set(jpeg_views(frame, scene, self.cams, blank=blank), self.cfg)
