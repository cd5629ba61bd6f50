"""The MCAP recording of a demo drive (`planner-service drive --mcap OUT.mcap`), one file per episode.

Per 2 Hz tick, at the tick's time on the world's clock (t = 0 at the episode's start):
- the six cameras on `/cam/{camera}/compressed` (`foxglove.CompressedImage`, the JPEGs the service was sent) and
  the ego state on `/ego/state` (JSON): what a vehicle records, so a recorded drive replays with `replay`;
- the ego pose as `foxglove.FrameTransform` world -> base_link on `/tf` (the rear axle; x forward, y left);
- `/scene` (`foxglove.SceneUpdate`): the road (edges and lane lines, once, in `world`), the other vehicles as
  boxes (`world`, replaced each tick) and the ego's box (`base_link`);
- the plan on `/planner/trajectory` and the expert's path from the same state on `/expert/trajectory`
  (`foxglove.PosesInFrame` in base_link), the timings on `/planner/timing` (JSON, for a plot) and, when the
  answer carries attention, the camera shares on `/planner/explain` (JSON);
- `/planner/log` (`foxglove.Log`): each tick's timing or refusal, and the collision and off-road events.

What it does not know: HTTP and the model; `planner_service.demo.drive` hands it each tick's world and answer.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from planner_service.demo.world import CAR_HEIGHT, CAR_LENGTH, CAR_WIDTH, LANE_WIDTH, REAR_OVERHANG, Frame, Road
from planner_service.mcap.logio import (LogWriter, compressed_image, frame_transform, log_entry, ns,
                                        poses_in_frame, stamp, yaw_quaternion)
from planner_service.mcap.topics import (EGO_FRAME, EGO_STATE_SCHEMA, EGO_TOPIC, EXPERT_TOPIC, EXPLAIN_SCHEMA,
                                         EXPLAIN_TOPIC, LOG_TOPIC, SCENE_TOPIC, TF_TOPIC, TIMING_SCHEMA, TIMING_TOPIC,
                                         TRAJECTORY_TOPIC, WORLD_FRAME, camera_topic, explain_shares)

EGO_RGB = (250, 130, 0)
ROAD_RGB = (240, 240, 235)


def write_vehicle_tick(writer: LogWriter, t_ns: int, images: Mapping[str, bytes], ego_state: Mapping) -> None:
    """What a vehicle records per tick: each camera's frame and the ego state."""
    for camera, data in images.items():
        writer.write(camera_topic(camera), compressed_image(t_ns, camera, data), t_ns)
    writer.write_json(EGO_TOPIC, EGO_STATE_SCHEMA, dict(ego_state), t_ns)


def _color(rgb, alpha: float = 1.0) -> Color:
    return Color(r=rgb[0] / 255, g=rgb[1] / 255, b=rgb[2] / 255, a=alpha)


def _box(x: float, y: float, heading: float, rgb) -> CubePrimitive:
    """A vehicle box from its rear-axle pose: the centre lies half a length minus the rear overhang ahead."""
    ahead = CAR_LENGTH / 2 - REAR_OVERHANG
    cx, cy = x + ahead * math.cos(heading), y + ahead * math.sin(heading)
    pose = Pose(position={"x": cx, "y": cy, "z": CAR_HEIGHT / 2}, orientation=yaw_quaternion(heading))
    return CubePrimitive(pose=pose, size={"x": CAR_LENGTH, "y": CAR_WIDTH, "z": CAR_HEIGHT}, color=_color(rgb))


def road_entity(t_ns: int, road: Road) -> SceneEntity:
    """The road's edges (solid) and lane lines (dashed, as a line list) in the world frame."""
    s = np.arange(0.0, road.length, 1.0)
    entity = SceneEntity(timestamp=stamp(t_ns), frame_id=WORLD_FRAME, id="road")

    def points(d: float) -> list[Point3]:
        x, y, _ = road.to_world(s, np.full_like(s, d))
        return [Point3(x=float(a), y=float(b), z=0.02) for a, b in zip(x, y)]

    for d in (road.half_width, -road.half_width):
        entity.lines.append(LinePrimitive(type=LinePrimitive.LINE_STRIP, thickness=0.2, points=points(d),
                                          color=_color(ROAD_RGB)))
    for i in range(1, road.lanes):
        pts = points(-road.half_width + i * LANE_WIDTH)
        dashes = [p for j in range(0, len(pts) - 3, 9) for p in (pts[j], pts[j + 3])]
        entity.lines.append(LinePrimitive(type=LinePrimitive.LINE_LIST, thickness=0.15, points=dashes,
                                          color=_color(ROAD_RGB)))
    return entity


class DriveRecorder:
    """One episode's MCAP; `tick(...)` per 2 Hz tick, `finish()` (or the context manager) at the end."""

    def __init__(self, path: str | Path):
        self.writer = LogWriter(path)
        self._road_written = False

    def __enter__(self) -> "DriveRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.finish()

    def finish(self) -> None:
        self.writer.finish()

    def tick(self, road: Road, frame: Frame, images: Mapping[str, bytes], ego_state: Mapping,
             plan: np.ndarray | None, expert: np.ndarray, record: Mapping, attention=None) -> None:
        """`plan`, `expert`: (K, 3) in the ego frame; `record`: drive's tick record (timing_ms or refused,
        collision, off_road); `attention`: the answer's, when it sent one."""
        t = ns(round(frame.t, 3))
        w = self.writer
        write_vehicle_tick(w, t, images, ego_state)
        w.write(TF_TOPIC, frame_transform(t, WORLD_FRAME, EGO_FRAME, frame.ego), t)
        update = SceneUpdate()
        if not self._road_written:
            update.entities.append(road_entity(t, road))
            self._road_written = True
        traffic = SceneEntity(timestamp=stamp(t), frame_id=WORLD_FRAME, id="traffic")
        for (x, y, h), rgb in zip(frame.cars, frame.colors):
            traffic.cubes.append(_box(float(x), float(y), float(h), [int(c) for c in rgb]))
        ego = SceneEntity(timestamp=stamp(t), frame_id=EGO_FRAME, id="ego", frame_locked=True)
        ego.cubes.append(_box(0.0, 0.0, 0.0, EGO_RGB))
        update.entities.extend([traffic, ego])
        w.write(SCENE_TOPIC, update, t)
        w.write(EXPERT_TOPIC, poses_in_frame(t, expert, EGO_FRAME), t)
        timing = record.get("timing_ms")
        if timing is not None:
            w.write(TRAJECTORY_TOPIC, poses_in_frame(t, plan, EGO_FRAME), t)
            w.write_json(TIMING_TOPIC, TIMING_SCHEMA, timing, t)
            shares = explain_shares(attention)
            if shares is not None:
                w.write_json(EXPLAIN_TOPIC, EXPLAIN_SCHEMA, shares, t)
            w.write(LOG_TOPIC, log_entry(t, "INFO", "planned in {total:.1f} ms (decode {decode:.1f}, vis_enc "
                                                    "{vis_enc:.1f}, core_gen {core_gen:.1f}, queue {queue:.1f})"
                                         .format(**timing)), t)
        else:
            w.write(LOG_TOPIC, log_entry(t, "WARNING", f"refused ({record.get('refused')}): following the last "
                                                       "plan"), t)
        if record.get("collision"):
            w.write(LOG_TOPIC, log_entry(t, "ERROR", "collision"), t)
        if record.get("off_road"):
            w.write(LOG_TOPIC, log_entry(t, "ERROR", "off road"), t)


def episode_path(mcap: str | Path, index: int, episodes: int) -> Path:
    """OUT.mcap for a single episode; OUT-N.mcap for episode N of several."""
    p = Path(mcap)
    return p if episodes == 1 else p.with_name(f"{p.stem}-{index}{p.suffix}")
