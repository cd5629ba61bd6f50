"""The topics and schemas that MCAP logs in and out of the service agree on, and their defaults.

Inputs (what a vehicle records, what `make-demo-log` and `drive --mcap` write):
- `/cam/{camera}/compressed`: `foxglove.CompressedImage` (format "jpeg" or "png") per camera of `CAMERAS`;
  ROS 2 `sensor_msgs/msg/CompressedImage` is read too. A frame's time is its header timestamp when set, else
  the message's log time.
- `/ego/state`: a JSON message (schema `EGO_STATE_SCHEMA`) with the service's ego state: route command, velocity
  [vx, vy] m/s and acceleration [ax, ay] m/s^2 in the rear-axle frame (x forward, y left). A tick uses the latest
  one logged at or before its frames.

Outputs (`replay`; `drive --mcap` writes the same planner topics), on the log's clock:
- `/planner/trajectory`: `foxglove.PosesInFrame` in frame `base_link` (the ego's rear axle at the tick);
- `/planner/timing`: JSON, the answer's per-stage milliseconds (`TIMING_SCHEMA`);
- `/planner/status`: JSON, the streaming answer's history fields, seed and request id (`STATUS_SCHEMA`);
- `/planner/explain`: JSON, per-camera attention shares, only when the answer carries them;
- `/planner/log`: `foxglove.Log`, refusals (a missing camera, a late frame), history resets and read errors.

Time is nanoseconds on the log's clock in MCAP and seconds (float) towards the service.
"""

from __future__ import annotations

from planner_service.config import CAMERAS

TICK_S = 0.5  # the planner's 2 Hz
SKEW_TOLERANCE_S = 0.1  # the frames of one tick lie within this of its first frame
EGO_TOPIC = "/ego/state"
TRAJECTORY_TOPIC = "/planner/trajectory"
TIMING_TOPIC = "/planner/timing"
STATUS_TOPIC = "/planner/status"
EXPLAIN_TOPIC = "/planner/explain"
LOG_TOPIC = "/planner/log"
EXPERT_TOPIC = "/expert/trajectory"
TF_TOPIC = "/tf"
SCENE_TOPIC = "/scene"
EGO_FRAME = "base_link"
WORLD_FRAME = "world"

FOXGLOVE_IMAGE = "foxglove.CompressedImage"
ROS2_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE_SCHEMAS = (FOXGLOVE_IMAGE, ROS2_IMAGE)


def camera_topic(camera: str) -> str:
    return f"/cam/{camera}/compressed"


DEFAULT_CAMERA_TOPICS: dict[str, str] = {c: camera_topic(c) for c in CAMERAS}


def camera_topics(overrides: list[str] | None = None) -> dict[str, str]:
    """The camera -> topic map: the defaults, with `camera=/topic` overrides (the CLI's `--camera`)."""
    topics = dict(DEFAULT_CAMERA_TOPICS)
    for item in overrides or []:
        camera, sep, topic = item.partition("=")
        if not sep or not topic:
            raise ValueError(f"--camera wants CAMERA=/topic, got {item!r}")
        if camera not in topics:
            raise ValueError(f"unknown camera {camera!r}: the cameras are {', '.join(CAMERAS)}")
        topics[camera] = topic
    if len(set(topics.values())) != len(topics):
        raise ValueError(f"two cameras share a topic: {topics}")
    return topics


EGO_STATE_SCHEMA = {
    "title": "planner.EgoState",
    "type": "object",
    "properties": {
        "command": {"type": "string", "enum": ["left", "straight", "right", "unknown"]},
        "velocity": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
        "acceleration": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
    },
    "required": ["command", "velocity", "acceleration"],
}

TIMING_SCHEMA = {
    "title": "planner.Timing",
    "type": "object",
    "properties": {k: {"type": "number"} for k in ("decode", "vis_enc", "core_gen", "other", "queue", "total")},
}

STATUS_SCHEMA = {
    "title": "planner.Status",
    "type": "object",
    "properties": {"tick": {"type": "integer"}, "timestamp": {"type": "number"}, "seed": {"type": "integer"},
                   "request_id": {"type": "string"}, "history_frames": {"type": "integer"},
                   "history_padded": {"type": "boolean"}, "history_reset": {"type": "boolean"}},
}

EXPLAIN_SCHEMA = {
    "title": "planner.Explain",
    "type": "object",
    "properties": {k: {"type": "number"} for k in (*CAMERAS, "state", "actions")},
}


def explain_shares(attention) -> dict | None:
    """An answer's `attention` (None when it has none) as the flat `/planner/explain` message: per camera its share
    summed over its reference latent frames, and the state's and the actions' own, each averaged over the steps."""
    if attention is None or not attention.steps:
        return None
    steps = attention.steps
    shares = {c: sum(sum(s.cameras[c]) for s in steps) / len(steps) for c in steps[0].cameras}
    shares["state"] = sum(s.state for s in steps) / len(steps)
    shares["actions"] = sum(s.actions for s in steps) / len(steps)
    return shares
