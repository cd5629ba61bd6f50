"""`planner-service drive`: the demo world as a vehicle client of a running service.

Per 2 Hz tick the world renders six 1920x1080 JPEGs (the rig of `planner_service.demo.cameras`), posts them with
the ego state and the tick's timestamp to `/v1/vehicles/{id}/plan` (the streaming API: the service keeps the
history), and the ego follows the returned trajectory for 0.5 s with the closed loop's tracker
(`planner_service.demo.tracker`). The first history - 1 ticks are driven by the expert while the service fills its
history, as in the closed-loop evaluation.

Written to `--out`: `episode-N.gif` (per tick: the six views and a bird's-eye view of the road with the plan in
blue and the expert's path from the same state in green), `episode-N.png` (one tick of that, full size) and
`episode-N.json` (per tick: plan, timings, collision / off-road). What it does not know: the model; it only
speaks HTTP through `planner_service.client`.
"""

from __future__ import annotations

import copy
import json
import logging
import math
from pathlib import Path

import cv2
import numpy as np

from planner_service.client import PlannerClient
from planner_service.config import CAMERAS
from planner_service.demo.cameras import Scene, jpeg_views, rig
from planner_service.demo.data import relative_pose
from planner_service.demo.tracker import tracker
from planner_service.demo.world import (CAR_LENGTH, CAR_WIDTH, FRAME_DT, LANE_WIDTH, REAR_OVERHANG,
                                        SUBSTEPS, World)

log = logging.getLogger(__name__)

BEV_SIZE = 360
BEV_SCALE = 4.0  # pixels per metre
TILE_W, TILE_H = 320, 180


def _bev_point(p: np.ndarray) -> np.ndarray:
    """Ego-frame points (..., 2) -> BEV pixels: the ego's rear axle at the centre, forward up, left left."""
    c = BEV_SIZE / 2
    return np.stack([c - p[..., 1] * BEV_SCALE, c + BEV_SIZE * 0.15 - p[..., 0] * BEV_SCALE], -1)


def _to_ego(world_xy: np.ndarray, ego: tuple[float, float, float]) -> np.ndarray:
    ex, ey, eh = ego
    c, s = math.cos(eh), math.sin(eh)
    dx, dy = world_xy[..., 0] - ex, world_xy[..., 1] - ey
    return np.stack([c * dx + s * dy, -s * dx + c * dy], -1)


def _box(x: float, y: float, h: float) -> np.ndarray:
    c, s = math.cos(h), math.sin(h)
    lx = np.array([-REAR_OVERHANG, CAR_LENGTH - REAR_OVERHANG, CAR_LENGTH - REAR_OVERHANG, -REAR_OVERHANG])
    ly = np.array([-CAR_WIDTH / 2, -CAR_WIDTH / 2, CAR_WIDTH / 2, CAR_WIDTH / 2])
    return np.stack([x + c * lx - s * ly, y + s * lx + c * ly], -1)


def bird_eye(world: World, plan: np.ndarray | None, expert: np.ndarray | None) -> np.ndarray:
    """uint8 RGB (BEV_SIZE, BEV_SIZE, 3): road, lanes, vehicles, the plan (blue) and the expert's path (green),
    both (K, 3) in the ego frame."""
    img = np.full((BEV_SIZE, BEV_SIZE, 3), (70, 110, 55), np.uint8)
    r, f = world.road, world.frame()
    s = np.arange(max(0.0, f.s - 60), min(r.length, f.s + 80), 1.0)
    h = r.half_width

    def line(d):
        x, y, _ = r.to_world(s, np.full_like(s, d))
        return _bev_point(_to_ego(np.stack([x, y], -1), f.ego))

    left, right = line(h), line(-h)
    road = np.concatenate([left, right[::-1]])
    cv2.fillPoly(img, [np.round(road * 8).astype(np.int32)], (80, 80, 84), shift=3)
    for edge in (left, right):
        cv2.polylines(img, [np.round(edge * 8).astype(np.int32)], False, (240, 240, 235), 1, cv2.LINE_AA, shift=3)
    for i in range(1, r.lanes):
        pts = line(-h + i * LANE_WIDTH)
        for j in range(0, len(pts) - 3, 9):
            cv2.line(img, tuple(np.round(pts[j]).astype(int)), tuple(np.round(pts[j + 3]).astype(int)),
                     (220, 220, 215), 1, cv2.LINE_AA)
    for (x, y, hh), color in zip(f.cars, f.colors):
        box = _bev_point(_to_ego(_box(x, y, hh), f.ego))
        cv2.fillPoly(img, [np.round(box * 8).astype(np.int32)], tuple(int(c) for c in color), shift=3)
    ego = _bev_point(_to_ego(_box(*f.ego), f.ego))
    cv2.fillPoly(img, [np.round(ego * 8).astype(np.int32)], (250, 130, 0), shift=3)
    for path, color in ((expert, (60, 230, 60)), (plan, (60, 140, 255))):
        if path is None:
            continue
        pts = _bev_point(np.concatenate([[[0.0, 0.0]], path[:, :2]]))
        cv2.polylines(img, [np.round(pts * 8).astype(np.int32)], False, color, 2, cv2.LINE_AA, shift=3)
        for p in pts[1:]:
            cv2.circle(img, tuple(np.round(p).astype(int)), 2, color, -1, cv2.LINE_AA)
    cv2.putText(img, f"t {f.t:4.1f} s  v {f.v:4.1f} m/s  {f.command}", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (255, 255, 255), 1, cv2.LINE_AA)
    return img


def panel(views: list[np.ndarray], bev: np.ndarray, cameras=CAMERAS) -> np.ndarray:
    """Six views in a 2 x 3 grid (front row: front_left, front, front_right; rear row: rear_left, rear,
    rear_right, as a driver would lay them out) beside the bird's-eye view: uint8 RGB (360, 1320, 3)."""
    by_name = {n: cv2.resize(v, (TILE_W, TILE_H), interpolation=cv2.INTER_AREA) for n, v in zip(cameras, views)}
    for n, v in by_name.items():
        cv2.putText(v, n, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    top = np.concatenate([by_name["front_left"], by_name["front"], by_name["front_right"]], 1)
    bottom = np.concatenate([by_name["rear_left"], by_name["rear"], by_name["rear_right"]], 1)
    return np.concatenate([np.concatenate([top, bottom], 0), bev], 1)


def expert_path(world: World, ticks: int = 12) -> np.ndarray:
    """The expert's next poses from the world's current state (a copy), in the current ego frame."""
    w = copy.deepcopy(world)
    start = (w.ego.x, w.ego.y, w.ego.heading)
    out = []
    for _ in range(ticks):
        f = w.advance()
        out.append(f.ego)
    return relative_pose(np.array(start), np.array(out))


def ego_state_json(frame) -> dict:
    return {"command": frame.command, "velocity": [float(frame.v), 0.0],
            "acceleration": [float(frame.a), float(frame.v * frame.v * frame.kappa)]}


def drive_episode(client, seed: int, seconds: float, vehicle: str, out: Path, index: int,
                  history: int = 4, timeout_ms: float | None = None) -> dict:
    w = World(seed)
    scene = Scene(w.road)
    cams = rig()
    names = [c.name for c in cams]
    panels, ticks = [], []
    client.end_session(vehicle)
    for tick in range(history - 1 + round(seconds / FRAME_DT)):
        f = w.frame()
        images = jpeg_views(f, scene, cams)
        resp = client.plan_vehicle(vehicle, images, ego_state_json(f), timestamp=round(f.t, 3), seed=seed + tick,
                                     timeout_ms=timeout_ms)
        plan = np.array([[p.x, p.y, p.heading] for p in resp.trajectory])
        expert = expert_path(w)
        driving = tick >= history - 1
        views = [cv2.cvtColor(cv2.imdecode(np.frombuffer(images[n], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                 for n in names]
        panels.append(panel(views, bird_eye(w, plan if driving else None, expert), names))
        collided = off = False
        for _ in range(SUBSTEPS):
            w.step(tracker(plan, w.ego.v) if driving else None)
            collided |= w.collision()
            off |= w.off_road()
        ticks.append({"t": f.t, "driving": driving, "command": f.command, "plan": plan.round(3).tolist(),
                      "timing_ms": resp.timing_ms.model_dump(), "collision": collided, "off_road": off})
        if collided or off:
            break
    client.end_session(vehicle)
    try:
        from PIL import Image
    except ImportError:  # the `demo` extra; the PNG and JSON are written without it
        log.warning("Pillow is not installed (pip install 'planner-service[demo]'): no GIF")
    else:
        frames = [Image.fromarray(p) for p in panels]
        frames[0].save(out / f"episode-{index}.gif", save_all=True, append_images=frames[1:],
                       duration=int(FRAME_DT * 1000), loop=0, optimize=True)
    pick = min(len(panels) - 1, history - 1 + len(panels) // 2)
    cv2.imwrite(str(out / f"episode-{index}.png"), cv2.cvtColor(panels[pick], cv2.COLOR_RGB2BGR))
    summary = {"seed": seed, "ticks": len(ticks), "collision": any(t["collision"] for t in ticks),
               "off_road": any(t["off_road"] for t in ticks), "progress_m": round(w.ego.s - 40.0, 1),
               "median_total_ms": float(np.median([t["timing_ms"]["total"] for t in ticks]))}
    (out / f"episode-{index}.json").write_text(json.dumps({**summary, "ticks": ticks}) + "\n")
    return summary


def main(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with PlannerClient(args.url, token=args.token, timeout=30.0) as client:
        model = client.model()
        log.info("driving with %s (trained: %s)", model.get("name"), model.get("trained"))
        for i in range(args.episodes):
            s = drive_episode(client, args.seed + i, args.seconds, args.vehicle, out, i, timeout_ms=args.timeout_ms)
            log.info("episode %d: %s", i, s)
            print(json.dumps(s))
    return 0

