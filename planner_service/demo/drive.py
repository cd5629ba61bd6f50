"""`planner-service drive`: the demo world as a vehicle client of a running service.

Per 2 Hz tick the world renders six 1920x1080 JPEGs (the rig of `planner_service.demo.cameras`), posts them with
the ego state and the tick's timestamp to `/v1/vehicles/{id}/plan` (the streaming API: the service keeps the
history), and the ego follows the returned trajectory for 0.5 s with the closed loop's tracker
(`planner_service.demo.tracker`). The first history - 1 ticks are driven by the expert while the service fills its
history, as in the closed-loop evaluation.

A refused or late tick (a 503 such as `deadline` or `overloaded`, a 429, a 5xx, the client's timeout, a lost
connection) is what a vehicle meets under load: the ego keeps following its last plan (the poses not yet due,
in the current frame; with none left it brakes), the tick is drawn as refused and the episode goes on. An
answer that says the request itself is wrong (any other 4xx) ends the run, after the files are written.

Written to `--out`: `episode-N.gif` (per tick: the six views and a bird's-eye view of the road with the plan in
blue, a held plan of a refused tick in violet, and the expert's path from the same state in green; one palette
for every frame, so each colour stays the same), `episode-N.png` (one tick of that, full size) and
`episode-N.json` (per tick: plan, timings or the refusal, collision / off-road), written even when the episode
ends early; with `--mcap OUT.mcap` each episode also as MCAP (`planner_service.mcap.record`). What it does
not know: the model; it only speaks HTTP through `planner_service.client`.
"""

from __future__ import annotations

import copy
import json
import logging
import math
from pathlib import Path

import cv2
import httpx
import numpy as np

from planner_service.client import PlannerClient, PlannerError, PlannerTimeout
from planner_service.config import CAMERAS
from planner_service.demo.cameras import ASPHALT, CURB, GRASS, MARK, SKY_HORIZON, SKY_TOP, VERGE, Scene, \
    jpeg_views, rig
from planner_service.demo.data import relative_pose
from planner_service.demo.explain_view import draw_shares
from planner_service.demo.tracker import tracker
from planner_service.demo.world import (CAR_LENGTH, CAR_WIDTH, FRAME_DT, LANE_WIDTH, REAR_OVERHANG,
                                        SUBSTEPS, TRAFFIC_COLORS, World)
from planner_service.mcap import open_recorder

log = logging.getLogger(__name__)

BEV_SIZE = 360
BEV_SCALE = 4.0  # pixels per metre
TILE_W, TILE_H = 320, 180
EGO_COLOR = (250, 130, 0)
PLAN_COLOR = (60, 140, 255)
HELD_COLOR = (190, 90, 255)  # the last plan, followed on a refused tick
EXPERT_COLOR = (60, 230, 60)
REFUSED_COLOR = (220, 30, 30)
TEXT_COLOR = (255, 255, 255)
# Statuses under which a vehicle goes on with its last plan: the service could not answer in time or now.
RETRY_STATUSES = frozenset({408, 429})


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


def _text(img: np.ndarray, text: str, org: tuple[int, int], color=TEXT_COLOR) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)


def _legend(img: np.ndarray, entries: list[tuple[str, tuple[int, int, int]]]) -> None:
    """Line samples with their names in the bird's-eye view's lower left corner, on a dark box."""
    y0 = BEV_SIZE - 8 - 16 * len(entries)
    cv2.rectangle(img, (4, y0 - 4), (150, BEV_SIZE - 6), (30, 30, 30), -1)
    for i, (name, color) in enumerate(entries):
        y = y0 + 16 * i + 8
        cv2.line(img, (10, y), (34, y), color, 2, cv2.LINE_AA)
        _text(img, name, (40, y + 4))


def bird_eye(world: World, plan: np.ndarray | None, expert: np.ndarray | None,
             refused: str | None = None) -> np.ndarray:
    """uint8 RGB (BEV_SIZE, BEV_SIZE, 3): road, lanes, vehicles, the plan (blue; violet: the last plan held on a
    refused tick, named by `refused`) and the expert's path (green), both (K, 3) in the ego frame, with a legend."""
    img = np.full((BEV_SIZE, BEV_SIZE, 3), GRASS, np.uint8)
    r, f = world.road, world.frame()
    s = np.arange(max(0.0, f.s - 60), min(r.length, f.s + 80), 1.0)
    h = r.half_width

    def line(d):
        x, y, _ = r.to_world(s, np.full_like(s, d))
        return _bev_point(_to_ego(np.stack([x, y], -1), f.ego))

    left, right = line(h), line(-h)
    road = np.concatenate([left, right[::-1]])
    cv2.fillPoly(img, [np.round(road * 8).astype(np.int32)], ASPHALT, shift=3)
    for edge in (left, right):
        cv2.polylines(img, [np.round(edge * 8).astype(np.int32)], False, MARK, 1, cv2.LINE_AA, shift=3)
    for i in range(1, r.lanes):
        pts = line(-h + i * LANE_WIDTH)
        for j in range(0, len(pts) - 3, 9):
            cv2.line(img, tuple(np.round(pts[j]).astype(int)), tuple(np.round(pts[j + 3]).astype(int)),
                     (220, 220, 215), 1, cv2.LINE_AA)
    for (x, y, hh), color in zip(f.cars, f.colors):
        box = _bev_point(_to_ego(_box(x, y, hh), f.ego))
        cv2.fillPoly(img, [np.round(box * 8).astype(np.int32)], tuple(int(c) for c in color), shift=3)
    ego = _bev_point(_to_ego(_box(*f.ego), f.ego))
    cv2.fillPoly(img, [np.round(ego * 8).astype(np.int32)], EGO_COLOR, shift=3)
    plan_color = HELD_COLOR if refused else PLAN_COLOR
    for path, color in ((expert, EXPERT_COLOR), (plan, plan_color)):
        if path is None or not len(path):
            continue
        pts = _bev_point(np.concatenate([[[0.0, 0.0]], path[:, :2]]))
        cv2.polylines(img, [np.round(pts * 8).astype(np.int32)], False, color, 2, cv2.LINE_AA, shift=3)
        for p in pts[1:]:
            cv2.circle(img, tuple(np.round(p).astype(int)), 2, color, -1, cv2.LINE_AA)
    _text(img, f"t {f.t:4.1f} s  v {f.v:4.1f} m/s  {f.command}", (6, 16))
    if refused:
        cv2.rectangle(img, (4, 22), (BEV_SIZE - 4, 40), REFUSED_COLOR, -1)
        _text(img, f"REFUSED ({refused}): last plan held", (8, 36))
    _legend(img, [("plan", PLAN_COLOR), ("held plan", HELD_COLOR), ("expert path", EXPERT_COLOR)])
    return img


def panel(views: list[np.ndarray], bev: np.ndarray, cameras=CAMERAS) -> np.ndarray:
    """Six views in a 2 x 3 grid (front row: front_left, front, front_right; rear row: rear_left, rear,
    rear_right, as a driver would lay them out) beside the bird's-eye view: uint8 RGB (360, 1320, 3)."""
    by_name = {n: cv2.resize(v, (TILE_W, TILE_H), interpolation=cv2.INTER_AREA) for n, v in zip(cameras, views)}
    for n, v in by_name.items():
        _text(v, n, (6, 16))
    top = np.concatenate([by_name["front_left"], by_name["front"], by_name["front_right"]], 1)
    bottom = np.concatenate([by_name["rear_left"], by_name["rear"], by_name["rear_right"]], 1)
    return np.concatenate([np.concatenate([top, bottom], 0), bev], 1)


def gif_palette(first_panel: np.ndarray):
    """One P-mode palette image for every frame of an episode's GIF: the colours drawn exactly (the ego, traffic,
    paths, road, text) first, the rest of the 256 entries adapted to the first panel (the views' shades)."""
    from PIL import Image  # the `demo` extra

    fixed = [EGO_COLOR, PLAN_COLOR, HELD_COLOR, EXPERT_COLOR, REFUSED_COLOR, TEXT_COLOR, (30, 30, 30), (0, 0, 0),
             (20, 20, 20), (35, 45, 60), (220, 220, 215), GRASS, ASPHALT, MARK, VERGE, CURB,
             tuple(int(c) for c in SKY_TOP), tuple(int(c) for c in SKY_HORIZON), *TRAFFIC_COLORS]
    fixed = list(dict.fromkeys(tuple(int(c) for c in rgb) for rgb in fixed))
    adaptive = Image.fromarray(first_panel).quantize(256 - len(fixed), method=Image.Quantize.MEDIANCUT)
    rest = adaptive.getpalette()[:3 * (256 - len(fixed))]
    pal = Image.new("P", (1, 1))
    pal.putpalette([c for rgb in fixed for c in rgb] + rest + [0] * (768 - 3 * len(fixed) - len(rest)))
    return pal


def write_gif(path: Path, panels: list[np.ndarray]) -> None:
    """The panels as one GIF at 2 Hz, every frame mapped to one palette (no dithering: exact colours stay)."""
    from PIL import Image  # the `demo` extra

    pal = gif_palette(panels[0])
    frames = [Image.fromarray(p).quantize(palette=pal, dither=Image.Dither.NONE) for p in panels]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(FRAME_DT * 1000), loop=0,
                   optimize=False)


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


def refusal(exc: Exception) -> str | None:
    """The refusal a vehicle rides through (its short name), or None for an error that is the request's own."""
    if isinstance(exc, (PlannerTimeout, httpx.TimeoutException)):
        return "timeout"
    if isinstance(exc, httpx.TransportError):
        return "connection"
    if isinstance(exc, PlannerError) and (exc.status >= 500 or exc.status in RETRY_STATUSES):
        return f"{exc.status} {exc.code}"
    return None


def held_plan(world_plan: np.ndarray | None, age: int, ego: tuple[float, float, float]) -> np.ndarray:
    """The last plan's poses (K, 3; world frame, 0.5 s apart) not yet due `age` ticks after it was made, in the
    ego's current frame: the plan still ahead in time (0 rows: none left, the tracker brakes)."""
    if world_plan is None:
        return np.zeros((0, 3))
    return relative_pose(np.array(ego), world_plan[age:])


def to_world(plan: np.ndarray, ego: tuple[float, float, float]) -> np.ndarray:
    """Poses (K, 3) in the ego frame `ego` -> world frame."""
    ex, ey, eh = ego
    c, s = math.cos(eh), math.sin(eh)
    return np.stack([ex + c * plan[:, 0] - s * plan[:, 1], ey + s * plan[:, 0] + c * plan[:, 1],
                     eh + plan[:, 2]], -1)


def write_episode(out: Path, index: int, panels: list[np.ndarray], summary: dict, ticks: list[dict],
                  history: int) -> None:
    """episode-N.json, .png and (with Pillow) .gif of what was driven, however the episode ended."""
    (out / f"episode-{index}.json").write_text(json.dumps({**summary, "ticks": ticks}) + "\n")
    if not panels:
        return
    pick = min(len(panels) - 1, history - 1 + len(panels) // 2)
    cv2.imwrite(str(out / f"episode-{index}.png"), cv2.cvtColor(panels[pick], cv2.COLOR_RGB2BGR))
    try:
        write_gif(out / f"episode-{index}.gif", panels)
    except ImportError:  # the `demo` extra; the PNG and JSON are written without it
        log.warning("Pillow is not installed (pip install 'planner-service[demo]'): no GIF")


def drive_episode(client, seed: int, seconds: float, vehicle: str, out: Path, index: int,
                  history: int = 4, timeout_ms: float | None = None, recorder=None) -> dict:
    """One episode through the service; the summary (also in episode-N.json) counts refused ticks; each tick
    also into `recorder` (a `planner_service.mcap.record.DriveRecorder`) when one is given."""
    w = World(seed)
    scene = Scene(w.road)
    cams = rig()
    names = [c.name for c in cams]
    panels, ticks = [], []
    last_plan, plan_tick = None, 0  # (12, 3) world-frame poses of the last answered plan, and its tick
    ended = "completed"
    client.end_session(vehicle)
    try:
        for tick in range(history - 1 + round(seconds / FRAME_DT)):
            f = w.frame()
            images = jpeg_views(f, scene, cams)
            record = {"t": f.t, "driving": tick >= history - 1, "command": f.command}
            try:
                resp = client.plan_vehicle(vehicle, images, ego_state_json(f), timestamp=round(f.t, 3),
                                           seed=seed + tick, timeout_ms=timeout_ms, explain=True)
            except Exception as exc:  # noqa: BLE001 - refusal() decides which ones a vehicle rides through
                why = refusal(exc)
                if why is None:
                    ended = f"error: {exc}"
                    raise
                log.info("tick %d refused (%s): following the last plan", tick, why)
                plan, record["refused"] = held_plan(last_plan, tick - plan_tick, f.ego), why
                attention = None
            else:
                plan = np.array([[p.x, p.y, p.heading] for p in resp.trajectory])
                last_plan, plan_tick = to_world(plan, f.ego), tick
                record["timing_ms"] = resp.timing_ms.model_dump()
                attention = resp.attention
            expert = expert_path(w)
            views = [cv2.cvtColor(cv2.imdecode(np.frombuffer(images[n], np.uint8), cv2.IMREAD_COLOR),
                                  cv2.COLOR_BGR2RGB) for n in names]
            panels.append(panel(views, bird_eye(w, plan if record["driving"] else None, expert,
                                                record.get("refused")), names))
            if attention is not None:  # the plan's six camera shares under the views and on the bird's-eye view
                draw_shares(panels[-1], attention, TILE_W, TILE_H)
            collided = off = False
            for _ in range(SUBSTEPS):
                w.step(tracker(plan, w.ego.v) if record["driving"] else None)
                collided |= w.collision()
                off |= w.off_road()
            ticks.append({**record, "plan": plan.round(3).tolist(), "collision": collided, "off_road": off})
            if recorder is not None:
                recorder.tick(w.road, f, images, ego_state_json(f), plan, expert, ticks[-1], attention)
            if collided or off:
                ended = "collision" if collided else "off_road"
                break
    except KeyboardInterrupt:
        ended = "interrupted"
        raise
    finally:
        client.end_session(vehicle)
        answered = [t["timing_ms"]["total"] for t in ticks if "timing_ms" in t]
        summary = {"seed": seed, "ticks": len(ticks), "ended": ended,
                   "refused_ticks": sum("refused" in t for t in ticks),
                   "collision": any(t["collision"] for t in ticks),
                   "off_road": any(t["off_road"] for t in ticks), "progress_m": round(w.ego.s - 40.0, 1),
                   "median_total_ms": float(np.median(answered)) if answered else None}
        write_episode(out, index, panels, summary, ticks, history)
    return summary


def main(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with PlannerClient(args.url, token=args.token, timeout=args.http_timeout_s) as client:
        model = client.model()
        log.info("driving with %s (trained: %s)", model.get("name"), model.get("trained"))
        for i in range(args.episodes):
            with open_recorder(args.mcap, i, args.episodes) as recorder:
                s = drive_episode(client, args.seed + i, args.seconds, args.vehicle, out, i,
                                  timeout_ms=args.timeout_ms, recorder=recorder)
            log.info("episode %d: %s", i, s)
            print(json.dumps(s))
    return 0
