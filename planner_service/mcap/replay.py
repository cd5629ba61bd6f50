"""`planner-service replay`: a vehicle's MCAP log through the service's streaming API, the plans into an MCAP.

Streaming: the log is read in log-time order one chunk at a time (`logio.read_messages`), frames are grouped
into ticks as they come (`group_ticks`) and each tick is posted at once to `/v1/vehicles/{id}/plan` with
`planner_service.client`; nothing holds more than one tick of frames.

Ticks (the planner's 2 Hz): a tick opens at the first camera frame at or after its slot on a 0.5 s grid laid from
the log's first frame (minus the skew tolerance), and holds every camera's first frame within `tolerance_s` of
that opening frame; frames between slots (a camera faster than 2 Hz) are skipped. The tick's timestamp is its
opening frame's, and its ego state the latest `/ego/state` message at or before the tick's frames (its command,
velocity and acceleration; other fields a vehicle logs there are not sent). A frame's
time is its header timestamp when set, else its log time.

Missing and late frames are the service's business, exactly as for a vehicle: a tick without some camera is
posted as it is and the service's refusal (422 missing_image) is written to `/planner/log`, a tick after a gap
longer than the service's `session_max_gap_s` starts its history afresh (the answer says `history_reset`), a
refused or timed-out tick leaves the history as it was. Tick k is planned with seed `seed + k` when a seed is
given, so a replay of a recorded `drive` gets the plans that `drive` got.

The output lies on the log's clock (topics: `planner_service.mcap.topics`). It is finished (summary, index) also
when the log turns out corrupt halfway: the error names the topics, the plans so far stay readable.
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from planner_service.client import PlannerClient, PlannerError, PlannerTimeout
from planner_service.mcap.logio import (LogError, LogMessage, LogWriter, compressed_image, log_entry, log_span,
                                        log_topics, poses_in_frame, read_messages)
from planner_service.mcap.topics import (DEFAULT_CAMERA_TOPICS, EGO_FRAME, EGO_STATE_SCHEMA, EGO_TOPIC,
                                         EXPLAIN_SCHEMA, EXPLAIN_TOPIC, IMAGE_SCHEMAS, LOG_TOPIC, SKEW_TOLERANCE_S,
                                         STATUS_SCHEMA, STATUS_TOPIC, TICK_S, TIMING_SCHEMA, TIMING_TOPIC,
                                         TRAJECTORY_TOPIC, explain_shares)

EGO_FIELDS = tuple(EGO_STATE_SCHEMA["properties"])  # what the service's ego_state takes; a log's other fields stay


@dataclass
class Tick:
    index: int
    t_ns: int  # the opening frame's time
    images: dict[str, bytes] = field(default_factory=dict)  # camera -> JPEG / PNG bytes
    ego_state: dict | None = None


def frame_time(m: LogMessage) -> int:
    """A camera frame's time (ns): its header timestamp when set (foxglove or ROS 2), else its log time."""
    ts = getattr(m.message, "timestamp", None)
    if ts is not None and (ts.seconds or ts.nanos):
        return ts.seconds * 1_000_000_000 + ts.nanos
    header = getattr(m.message, "header", None)
    if header is not None and (header.stamp.sec or header.stamp.nanosec):
        return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec
    return m.log_time


def group_ticks(messages: Iterable[LogMessage], camera_of: Mapping[str, str], ego_topic: str = EGO_TOPIC,
                tolerance_s: float = SKEW_TOLERANCE_S, on_frame=None) -> Iterator[Tick]:
    """Camera frames (and ego states) in log-time order -> ticks, as the module docstring says.
    `on_frame(message, time_ns)` sees every camera frame (the `--with-inputs` copy)."""
    tol, period = round(tolerance_s * 1e9), round(TICK_S * 1e9)
    egos: deque[tuple[int, dict]] = deque(maxlen=16)  # (time ns, state) of the latest ego states
    origin = due = None  # the grid's origin and the next slot (ns)
    pending: Tick | None = None
    index = 0

    def close(tick: Tick) -> Tick:
        before = [s for t, s in egos if t <= tick.t_ns + tol]
        tick.ego_state = {k: before[-1][k] for k in EGO_FIELDS if k in before[-1]} if before else None
        return tick

    for m in messages:
        if m.topic == ego_topic:
            egos.append((m.log_time, m.message))
            continue
        t = frame_time(m)
        if on_frame is not None:
            on_frame(m, t)
        if pending is not None and t > pending.t_ns + tol:
            yield close(pending)
            pending = None
        if pending is None:
            if due is not None and t < due - tol:
                continue  # between slots
            origin = t if origin is None else origin
            pending, index = Tick(index, t), index + 1
            due = origin + period * (math.floor((t - origin + tol) / period) + 1)
        pending.images.setdefault(camera_of[m.topic], bytes(m.message.data))
    if pending is not None:
        yield close(pending)


def check_topics(path: str | Path, cameras: Mapping[str, str], ego_topic: str) -> None:
    """Refuses, before any plan, a log whose camera or ego topics are absent or of a schema not read here."""
    topics = log_topics(path)
    if not topics:
        return  # no summary (a log cut short): the topics are checked message by message
    images = sorted(t for t, (schema, _) in topics.items() if schema in IMAGE_SCHEMAS)
    for camera, topic in cameras.items():
        if topic not in topics:
            raise LogError(f"{path}: camera {camera}'s topic {topic} is not in the log (its image topics: "
                           f"{', '.join(images) or 'none'}; map one with --camera {camera}=/topic)")
        if topics[topic][0] not in IMAGE_SCHEMAS:
            raise LogError(f"{path}: topic {topic} (camera {camera}) has schema {topics[topic][0]!r}, not one of "
                           f"{', '.join(IMAGE_SCHEMAS)}")
    if ego_topic not in topics:
        raise LogError(f"{path}: the ego-state topic {ego_topic} is not in the log (--ego-topic names another)")
    if topics[ego_topic][1] != "json":
        raise LogError(f"{path}: topic {ego_topic} holds {topics[ego_topic][0]!r} in {topics[ego_topic][1]!r}, not "
                       "a JSON ego state (command, velocity, acceleration)")


class _Progress:
    """One status line on stderr: ticks done of the expected, log time, ticks per second."""

    def __init__(self, total: int | None, enabled: bool):
        self.total, self.enabled, self.start = total, enabled, time.perf_counter()

    def update(self, done: int, t_s: float) -> None:
        if not self.enabled:
            return
        rate = done / max(time.perf_counter() - self.start, 1e-9)
        of = f"/{self.total}" if self.total else ""
        bar = ""
        if self.total:
            filled = min(30, round(30 * done / self.total))
            bar = "[" + "#" * filled + "." * (30 - filled) + "] "
        sys.stderr.write(f"\rreplay {bar}{done}{of} ticks  log t {t_s:8.1f} s  {rate:5.2f} ticks/s")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def replay(log_path: str | Path, url: str, out: str | Path, *, cameras: Mapping[str, str] | None = None,
           ego_topic: str = EGO_TOPIC, tolerance_s: float = SKEW_TOLERANCE_S, seed: int | None = None,
           rate: float = 0.0, with_inputs: bool = False, vehicle: str = "replay", token: str | None = None,
           timeout_ms: float | None = 5000.0, explain: bool = False, progress: bool = False,
           client: PlannerClient | None = None) -> dict:
    """Replays `log_path` through the service at `url` into `out`; returns a summary (ticks, planned, refused,
    resets, ticks_per_s). `rate` 0 plays as fast as the service answers, 1 in real time (2 twice as fast).
    Raises `LogError` for a log it cannot read, after finishing `out` with the plans so far."""
    cameras = dict(cameras or DEFAULT_CAMERA_TOPICS)
    camera_of = {topic: camera for camera, topic in cameras.items()}
    own = client is None
    client = client or PlannerClient(url, token=token, timeout=30.0)
    stats = {"ticks": 0, "planned": 0, "refused": 0, "resets": 0}
    writer = LogWriter(out)
    bar = _Progress(None, False)

    def copy_input(m: LogMessage, t_ns: int) -> None:
        writer.write(m.topic, compressed_image(t_ns, camera_of[m.topic], bytes(m.message.data)), t_ns)

    start, first_t, last_t = time.perf_counter(), None, 0
    try:
        check_topics(log_path, cameras, ego_topic)
        span = log_span(log_path)
        bar = _Progress(round((span[1] - span[0]) / (TICK_S * 1e9)) + 1 if span else None, progress)
        messages = read_messages(log_path, [*cameras.values(), ego_topic])
        if with_inputs:
            messages = _copy_ego(messages, ego_topic, writer)
        client.end_session(vehicle)
        for tick in group_ticks(messages, camera_of, ego_topic, tolerance_s, copy_input if with_inputs else None):
            first_t, last_t = (tick.t_ns if first_t is None else first_t), tick.t_ns
            if rate > 0:  # real time (or a multiple): wait for the tick's moment on the log's clock
                time.sleep(max(0.0, start + (tick.t_ns - first_t) / 1e9 / rate - time.perf_counter()))
            _plan_tick(client, writer, tick, vehicle, seed, timeout_ms, explain, stats)
            stats["ticks"] += 1
            bar.update(stats["ticks"], tick.t_ns / 1e9)
    except LogError as exc:
        writer.write(LOG_TOPIC, log_entry(last_t, "ERROR", str(exc)), last_t)
        raise
    finally:
        bar.close()
        writer.finish()
        try:
            client.end_session(vehicle)
        except (httpx.HTTPError, PlannerError):
            pass
        if own:
            client.close()
    elapsed = time.perf_counter() - start
    return {**stats, "seconds": round(elapsed, 3), "ticks_per_s": round(stats["ticks"] / max(elapsed, 1e-9), 3)}


def _copy_ego(messages: Iterable[LogMessage], ego_topic: str, writer: LogWriter) -> Iterator[LogMessage]:
    for m in messages:
        if m.topic == ego_topic:
            writer.write_json(ego_topic, EGO_STATE_SCHEMA, m.message, m.log_time)
        yield m


def _plan_tick(client, writer: LogWriter, tick: Tick, vehicle: str, seed, timeout_ms, explain, stats) -> None:
    t = tick.t_ns
    if tick.ego_state is None:
        stats["refused"] += 1
        writer.write(LOG_TOPIC, log_entry(t, "WARNING", f"tick {tick.index}: no ego state logged yet"), t)
        return
    try:
        resp = client.plan_vehicle(vehicle, tick.images, tick.ego_state, timestamp=t / 1e9,
                                   seed=None if seed is None else seed + tick.index, timeout_ms=timeout_ms, explain=explain)
    except (PlannerError, PlannerTimeout) as exc:
        stats["refused"] += 1
        missing = sorted(set(DEFAULT_CAMERA_TOPICS) - set(tick.images))
        note = f" (cameras without a frame: {', '.join(missing)})" if missing else ""
        writer.write(LOG_TOPIC, log_entry(t, "WARNING", f"tick {tick.index}: not planned: {exc}{note}"), t)
        return
    stats["planned"] += 1
    poses = [[p.x, p.y, p.heading] for p in resp.trajectory]
    writer.write(TRAJECTORY_TOPIC, poses_in_frame(t, poses, EGO_FRAME), t)
    writer.write_json(TIMING_TOPIC, TIMING_SCHEMA, resp.timing_ms.model_dump(), t)
    writer.write_json(STATUS_TOPIC, STATUS_SCHEMA, {
        "tick": tick.index, "timestamp": t / 1e9, "seed": resp.seed, "request_id": resp.request_id,
        "history_frames": resp.history_frames, "history_padded": resp.history_padded,
        "history_reset": resp.history_reset}, t)
    if resp.history_reset and tick.index > 0:
        stats["resets"] += 1
        writer.write(LOG_TOPIC, log_entry(t, "INFO", f"tick {tick.index}: the service started the history afresh "
                                                     "(a gap in the log)"), t)
    shares = explain_shares(getattr(resp, "attention", None))
    if shares is not None:
        writer.write_json(EXPLAIN_TOPIC, EXPLAIN_SCHEMA, shares, t)
