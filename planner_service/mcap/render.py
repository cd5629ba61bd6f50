"""A still of a recorded drive drawn from its decoded MCAP topics, laid out as `deploy/foxglove-layout.json`.

Not a Foxglove screenshot: every pixel comes from the messages `drive --mcap` wrote, read back with the `mcap`
reader and decoded with Foxglove's schemas, then drawn with OpenCV. Top: the six `/cam/*/compressed` images at the
chosen tick. Bottom left, in place of the 3D panel: `/scene` (road lines, traffic and ego boxes) seen from above
in the ego's frame through `/tf`, with `/planner/trajectory` (blue) and `/expert/trajectory` (green). Bottom right:
`/planner/timing` over the drive (the plot panel), the tick's `/planner/explain` shares and `/planner/log` entries.

    python -m planner_service.mcap.render DRIVE.mcap OUT.png [--t SECONDS]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import cv2
import numpy as np

from planner_service.mcap.logio import log_span, log_topics, ns, poses_array, read_messages
from planner_service.mcap.topics import (DEFAULT_CAMERA_TOPICS, EXPERT_TOPIC, EXPLAIN_TOPIC, LOG_TOPIC, SCENE_TOPIC,
                                         TF_TOPIC, TIMING_TOPIC, TRAJECTORY_TOPIC)

TILE_W, TILE_H = 400, 225
CAMERA_ROWS = (("front_left", "front", "front_right"), ("rear_left", "rear", "rear_right"))
SCENE_W, SCENE_H, SCALE = 720, 420, 5.0  # the top-down scene: pixels, pixels per metre
PLOT_W = 3 * TILE_W - SCENE_W
PLOT_H, EXPLAIN_H = 190, 120  # the right column: timing plot, attention bars, then the log
FOOTER_H = 26
PLAN_BGR, EXPERT_BGR, TEXT = (255, 140, 60), (60, 230, 60), (235, 235, 235)
STAGE_BGR = {"total": (255, 255, 255), "decode": (80, 200, 255), "vis_enc": (255, 160, 80), "core_gen": (120, 120, 255),
             "queue": (180, 180, 180)}


def _text(img, text, org, scale=0.5, color=TEXT):
    """A label on a dark box, readable over any image."""
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x, y = org
    cv2.rectangle(img, (x - 3, y - h - 3), (x + w + 3, y + base + 1), (20, 20, 20), -1)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def _quat_yaw(q) -> float:
    return 2 * math.atan2(q.z, q.w)


def collect(path: str | Path, t_ns: int) -> dict:
    """The latest message of each topic at or before `t_ns`, the first scene (the road) and the timing series."""
    topics = log_topics(path)
    latest: dict[str, object] = {}
    road, timing, logs = None, [], []
    for m in read_messages(path, list(topics)):
        if m.topic == TIMING_TOPIC:
            timing.append((m.log_time, m.message))
        if m.log_time > t_ns:
            continue
        if m.topic == SCENE_TOPIC and road is None:
            road = next((e for e in m.message.entities if e.id == "road"), None)
        if m.topic == LOG_TOPIC and m.log_time == t_ns:
            logs.append(m.message)
        latest[m.topic] = m.message
    return {"latest": latest, "road": road, "timing": timing, "logs": logs}


def _cameras(latest) -> np.ndarray:
    rows = []
    for row in CAMERA_ROWS:
        tiles = []
        for camera in row:
            msg = latest.get(DEFAULT_CAMERA_TOPICS[camera])
            tile = np.zeros((TILE_H, TILE_W, 3), np.uint8)
            if msg is not None:
                img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
                tile = cv2.resize(img, (TILE_W, TILE_H), interpolation=cv2.INTER_AREA)
            _text(tile, DEFAULT_CAMERA_TOPICS[camera], (8, 20))
            tiles.append(tile)
        rows.append(np.concatenate(tiles, 1))
    return np.concatenate(rows, 0)


def _scene(data) -> np.ndarray:
    """Top-down in the ego frame: forward up, left left, the rear axle a third from the bottom."""
    img = np.full((SCENE_H, SCENE_W, 3), (40, 36, 32), np.uint8)
    latest = data["latest"]
    tf = latest.get(TF_TOPIC)
    ex, ey, eh = (tf.translation.x, tf.translation.y, _quat_yaw(tf.rotation)) if tf else (0.0, 0.0, 0.0)
    c, s = math.cos(eh), math.sin(eh)

    def px(xy_ego: np.ndarray) -> np.ndarray:  # (N, 2) ego metres -> pixels
        return np.stack([SCENE_W / 2 - xy_ego[:, 1] * SCALE, SCENE_H * 0.72 - xy_ego[:, 0] * SCALE], -1)

    def world_to_ego(xy: np.ndarray) -> np.ndarray:
        dx, dy = xy[:, 0] - ex, xy[:, 1] - ey
        return np.stack([c * dx + s * dy, -s * dx + c * dy], -1)

    def poly(points, color, closed=False, thickness=1):
        pts = np.round(points * 8).astype(np.int32)
        cv2.polylines(img, [pts], closed, color, thickness, cv2.LINE_AA, shift=3)

    if data["road"] is not None:
        for line in data["road"].lines:
            xy = world_to_ego(np.array([[p.x, p.y] for p in line.points]))
            pts = px(xy)
            if line.type == line.LINE_LIST:
                for a, b in zip(pts[0::2], pts[1::2]):
                    poly(np.stack([a, b]), (200, 200, 200))
            else:
                poly(pts, (235, 235, 235), thickness=2)
    scene = latest.get(SCENE_TOPIC)
    for entity in scene.entities if scene is not None else []:
        for cube in entity.cubes:
            hx, hy, h = cube.size.x / 2, cube.size.y / 2, _quat_yaw(cube.pose.orientation)
            corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
            rot = np.array([[math.cos(h), -math.sin(h)], [math.sin(h), math.cos(h)]])
            xy = corners @ rot.T + [cube.pose.position.x, cube.pose.position.y]
            if entity.frame_id != "base_link":
                xy = world_to_ego(xy)
            color = tuple(int(255 * v) for v in (cube.color.b, cube.color.g, cube.color.r))
            cv2.fillPoly(img, [np.round(px(xy) * 8).astype(np.int32)], color, cv2.LINE_AA, shift=3)
    for topic, color in ((EXPERT_TOPIC, EXPERT_BGR), (TRAJECTORY_TOPIC, PLAN_BGR)):
        msg = latest.get(topic)
        if msg is not None:
            pts = px(np.concatenate([[[0.0, 0.0]], poses_array(msg)[:, :2]]))
            poly(pts, color, thickness=2)
            for p in pts[1:]:
                cv2.circle(img, tuple(np.round(p).astype(int)), 3, color, -1, cv2.LINE_AA)
    _text(img, f"{SCENE_TOPIC}, {TF_TOPIC}: the 3D panel seen from above", (8, 20))
    _text(img, TRAJECTORY_TOPIC, (8, SCENE_H - 30), color=PLAN_BGR)
    _text(img, EXPERT_TOPIC, (8, SCENE_H - 10), color=EXPERT_BGR)
    return img


def _plot(data, t_ns: int) -> np.ndarray:
    h = PLOT_H
    img = np.full((h, PLOT_W, 3), (30, 30, 30), np.uint8)
    series = data["timing"]
    _text(img, f"{TIMING_TOPIC} (ms)", (8, 20))
    if len(series) >= 2:
        t = np.array([s[0] for s in series]) / 1e9
        top = max(s[1]["total"] for s in series) * 1.1
        x0, x1, y0, y1 = 50, PLOT_W - 10, h - 25, 35
        X = x0 + (t - t[0]) / max(t[-1] - t[0], 1e-9) * (x1 - x0)
        for k, color in STAGE_BGR.items():
            Y = y0 - np.array([s[1][k] for s in series]) / top * (y0 - y1)
            cv2.polylines(img, [np.round(np.stack([X, Y], -1)).astype(np.int32)], False, color, 1, cv2.LINE_AA)
        for i, (k, color) in enumerate(STAGE_BGR.items()):
            _text(img, k, (x0 + 8 + 85 * i, y1 + 14), 0.42, color)
        cv2.line(img, (x0, y0), (x1, y0), (120, 120, 120), 1)
        _text(img, f"{top:.0f}", (4, y1 + 4), 0.4)
        _text(img, "0", (30, y0 + 4), 0.4)
        cur = x0 + (t_ns / 1e9 - t[0]) / max(t[-1] - t[0], 1e-9) * (x1 - x0)
        cv2.line(img, (int(cur), y1), (int(cur), y0), (0, 200, 255), 1)
        _text(img, f"log time {t[0]:.1f} .. {t[-1]:.1f} s", (x0, h - 6), 0.4)
    return img


def _explain(data) -> np.ndarray:
    """The tick's `/planner/explain` shares as bars, one per camera."""
    img = np.full((EXPLAIN_H, PLOT_W, 3), (26, 26, 26), np.uint8)
    _text(img, f"{EXPLAIN_TOPIC} (this tick)", (8, 20))
    shares = data["latest"].get(EXPLAIN_TOPIC)
    if shares is None:
        _text(img, "no attention in this drive's answers", (8, 50), 0.45)
        return img
    names = [c for row in CAMERA_ROWS for c in row]
    top = max(max(shares[c] for c in names), 1e-9)
    slot = (PLOT_W - 20) // len(names)
    for i, camera in enumerate(names):
        x, height = 10 + i * slot, int((EXPLAIN_H - 62) * shares[camera] / top)
        cv2.rectangle(img, (x + 8, EXPLAIN_H - 24 - height), (x + slot - 8, EXPLAIN_H - 24), (255, 170, 80), -1)
        _text(img, f"{shares[camera]:.2f}", (x + 10, EXPLAIN_H - 28 - height), 0.38)
        _text(img, camera, (x + 4, EXPLAIN_H - 7), 0.36)
    return img


def _log(data) -> np.ndarray:
    h = SCENE_H - PLOT_H - EXPLAIN_H
    img = np.full((h, PLOT_W, 3), (22, 22, 22), np.uint8)
    _text(img, f"{LOG_TOPIC} (this tick)", (8, 20))
    lines = []
    for entry in data["logs"]:
        level = {1: "DEBUG", 2: "INFO", 3: "WARN", 4: "ERROR", 5: "FATAL"}.get(entry.level, "?")
        words, line = f"[{level}] {entry.message}".split(), ""
        for word in words:  # wrapped to the panel's width
            if len(line) + len(word) > 60:
                lines.append(line)
                line = "   "
            line += word + " "
        lines.append(line)
    for i, line in enumerate(lines[:6]):
        _text(img, line, (8, 46 + 22 * i), 0.45)
    return img


def render(path: str | Path, out: str | Path, t_s: float | None = None) -> Path:
    """Writes the still of the tick at `t_s` (default: the drive's middle tick) as a PNG; returns its path."""
    start, end = log_span(path)
    t_ns = ns(t_s) if t_s is not None else start + (end - start) // 2 // 500_000_000 * 500_000_000
    data = collect(path, t_ns)
    bottom = np.concatenate([_scene(data), np.concatenate([_plot(data, t_ns), _explain(data), _log(data)], 0)], 1)
    footer = np.full((FOOTER_H, bottom.shape[1], 3), (20, 20, 20), np.uint8)
    _text(footer, f"rendered from the decoded MCAP topics of {Path(path).name} at log time {t_ns / 1e9:.1f} s "
                  "(not a Foxglove screenshot)", (8, FOOTER_H - 8), 0.45, (0, 200, 255))
    img = np.concatenate([_cameras(data["latest"]), bottom, footer], 0)
    cv2.imwrite(str(out), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return Path(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("drive", metavar="DRIVE.mcap", help="a recording of `planner-service drive --mcap`")
    p.add_argument("out", metavar="OUT.png")
    p.add_argument("--t", type=float, default=None, help="the tick's log time, s (default: the middle tick)")
    args = p.parse_args(argv)
    print(render(args.drive, args.out, args.t))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
