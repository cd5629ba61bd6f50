"""Reading and writing MCAP for the service's topics, through the `mcap` library and Foxglove's protobuf schemas.

`LogWriter` registers protobuf channels with `mcap_protobuf`'s schema builder and JSON channels with their JSON
schema; it always finishes the file (summary, index, footer), also when the work that writes it fails, so a
partial output is still a valid MCAP. `read_messages` streams a log in log-time order chunk by chunk (bounded
memory) and decodes each message with the protobuf, ROS 2 or JSON decoder its channel names; a corrupt chunk or
an undecodable message raises `LogError` naming the topics it held. Builders of the Foxglove messages used here
(`compressed_image`, `poses_in_frame`, `log_entry`, `frame_transform`) live here too, in one place.

Units: nanoseconds for MCAP times, metres and radians for poses (SE(2) on the ground plane, z = 0).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
from mcap_protobuf.schema import register_schema
from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

LIBRARY = "planner-service"


class LogError(Exception):
    """A log the service cannot read: a missing or unknown topic, a corrupt chunk, an undecodable message."""


def ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


def stamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


class LogWriter:
    """An MCAP being written: `write(topic, protobuf_message, t_ns)`, `write_json(topic, schema, dict, t_ns)`.

    A topic's channel (and its schema) is registered on its first message. Use it as a context manager, or call
    `finish()`: either way the summary is written once, whatever happened before."""

    def __init__(self, path: str | Path, chunk_size: int = 1 << 20):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._file = open(path, "wb")
        self._mcap = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._mcap.start(profile="", library=LIBRARY)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._finished = False

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.finish()

    def _channel(self, topic: str, schema_name: str, register, encoding: str) -> int:
        if topic not in self._channels:
            if schema_name not in self._schemas:
                self._schemas[schema_name] = register()
            self._channels[topic] = self._mcap.register_channel(topic, encoding, self._schemas[schema_name])
        return self._channels[topic]

    def write(self, topic: str, message: Any, t_ns: int) -> None:
        name = type(message).DESCRIPTOR.full_name
        channel = self._channel(topic, name, lambda: register_schema(self._mcap, type(message)), "protobuf")
        self._mcap.add_message(channel, log_time=t_ns, data=message.SerializeToString(), publish_time=t_ns)

    def write_json(self, topic: str, schema: Mapping, data: Mapping, t_ns: int) -> None:
        name = schema["title"]
        register = lambda: self._mcap.register_schema(name, "jsonschema", json.dumps(schema).encode())  # noqa: E731
        channel = self._channel(topic, name, register, "json")
        self._mcap.add_message(channel, log_time=t_ns, data=json.dumps(data).encode(), publish_time=t_ns)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        self._mcap.add_metadata(name, dict(data))

    def finish(self) -> None:
        if not self._finished:
            self._finished = True
            try:
                self._mcap.finish()
            finally:
                self._file.close()


# -- Foxglove messages ---------------------------------------------------------------------------------------
def yaw_quaternion(heading: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(heading / 2), "w": math.cos(heading / 2)}


def compressed_image(t_ns: int, frame_id: str, data: bytes) -> CompressedImage:
    fmt = "png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "jpeg"
    return CompressedImage(timestamp=stamp(t_ns), frame_id=frame_id, data=data, format=fmt)


def poses_in_frame(t_ns: int, poses: np.ndarray, frame_id: str) -> PosesInFrame:
    """(K, 3) x, y, heading -> a PosesInFrame on the ground plane."""
    msg = PosesInFrame(timestamp=stamp(t_ns), frame_id=frame_id)
    for x, y, h in np.asarray(poses, dtype=float).reshape(-1, 3):
        msg.poses.append(Pose(position={"x": float(x), "y": float(y), "z": 0.0}, orientation=yaw_quaternion(h)))
    return msg


def poses_array(msg: PosesInFrame) -> np.ndarray:
    """A PosesInFrame on the ground plane -> (K, 3) x, y, heading."""
    return np.array([[p.position.x, p.position.y, 2 * math.atan2(p.orientation.z, p.orientation.w)]
                     for p in msg.poses]).reshape(-1, 3)


def frame_transform(t_ns: int, parent: str, child: str, pose: tuple[float, float, float]) -> FrameTransform:
    x, y, h = pose
    return FrameTransform(timestamp=stamp(t_ns), parent_frame_id=parent, child_frame_id=child,
                          translation={"x": float(x), "y": float(y), "z": 0.0}, rotation=yaw_quaternion(h))


def log_entry(t_ns: int, level: str, message: str, name: str = LIBRARY) -> Log:
    """level: DEBUG, INFO, WARNING, ERROR or FATAL."""
    return Log(timestamp=stamp(t_ns), level=Log.Level.Value(level), message=message, name=name)


# -- reading ----------------------------------------------------------------------------------------------
@dataclass
class LogMessage:
    topic: str
    schema: str  # the schema's name, e.g. foxglove.CompressedImage
    log_time: int  # ns
    message: Any  # the decoded message (protobuf, ROS 2 dynamic message or JSON dict)


class _JsonDecoders:
    """The decoder factory of JSON channels (the `mcap` library ships the protobuf and ROS 2 ones)."""

    def decoder_for(self, message_encoding: str, schema):
        return json.loads if message_encoding == "json" else None


def decoder_factories() -> list:
    """Fresh decoder factories for one file (they cache message classes by the file's schema ids)."""
    return [ProtobufDecoders(), Ros2Decoders(), _JsonDecoders()]


def log_topics(path: str | Path) -> dict[str, tuple[str, str]]:
    """topic -> (schema name, message encoding) of a log's channels (from its summary; empty when it has none)."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None:
        return {}
    return {c.topic: (summary.schemas[c.schema_id].name if c.schema_id else "", c.message_encoding)
            for c in summary.channels.values()}


def log_span(path: str | Path) -> tuple[int, int] | None:
    """(first, last) message log time of a log, ns, from its summary's statistics (None without them)."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    stats = summary.statistics if summary is not None else None
    return (stats.message_start_time, stats.message_end_time) if stats and stats.message_count else None


def read_messages(path: str | Path, topics: Iterable[str]) -> Iterator[LogMessage]:
    """The messages of `topics`, decoded, in log-time order, one chunk in memory at a time."""
    topics, factories = list(topics), decoder_factories()
    decoders: dict[int, Any] = {}
    with open(path, "rb") as f:
        try:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
        except (McapError, ValueError, OSError) as exc:  # the header or summary itself is unreadable
            raise LogError(f"{path}: not a readable MCAP ({exc})") from exc
        last = None
        messages = reader.iter_messages(topics=topics, log_time_order=True)
        while True:
            try:
                item = next(messages)
            except StopIteration:
                return
            except Exception as exc:  # noqa: BLE001  (zstd, lz4 and the CRC check raise their own types)
                raise LogError(_corrupt(path, summary, topics, last, exc)) from exc
            schema, channel, record = item
            if channel.id not in decoders:
                decoders[channel.id] = _decoder(factories, schema, channel)
            try:
                message = decoders[channel.id](record.data)
            except Exception as exc:  # noqa: BLE001
                raise LogError(f"{path}: topic {channel.topic}: a message at log time {record.log_time} ns "
                               f"does not decode as {schema.name if schema else 'its schema'} ({exc})") from exc
            last = record.log_time
            yield LogMessage(channel.topic, schema.name if schema else "", record.log_time, message)


def _decoder(factories, schema, channel):
    for factory in factories:
        decode = factory.decoder_for(channel.message_encoding, schema)
        if decode is not None:
            return decode
    name = schema.name if schema else "(no schema)"
    raise LogError(f"topic {channel.topic}: no decoder for schema {name!r} in encoding "
                   f"{channel.message_encoding!r} (protobuf, ROS 2 CDR and JSON are read)")


def _corrupt(path, summary, topics, last: int | None, exc: Exception) -> str:
    """A message naming the chunk that failed to read: the first chunk of the wanted topics not yet read."""
    where = "a chunk"
    if summary is not None and summary.chunk_indexes:
        wanted = {cid for cid, c in summary.channels.items() if c.topic in topics}
        chunks = [c for c in summary.chunk_indexes if wanted & set(c.message_index_offsets)
                  and (last is None or c.message_start_time >= last)]
        if chunks:
            first = min(chunks, key=lambda c: (c.message_start_time, c.chunk_start_offset))
            held = sorted(summary.channels[cid].topic for cid in first.message_index_offsets if cid in wanted)
            where = (f"the chunk at byte {first.chunk_start_offset} (log time {first.message_start_time} .. "
                     f"{first.message_end_time} ns) holding topics {', '.join(held)}")
    after = f" after log time {last} ns" if last is not None else ""
    return f"{path}: {where} is corrupt{after}: {type(exc).__name__}: {exc}"
