"""MCAP in and out through a live (tiny) service: a demo log and a recorded drive replay to drive's own plans;
topic mapping, camera skew, a missing camera, a gap (history reset), a corrupt chunk and unknown schemas; every
written file reads back with the `mcap` reader and decodes with Foxglove's schemas."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap_ros2.writer import Writer as Ros2Writer

from planner_service.cli import main as cli_main
from planner_service.client import PlannerClient
from planner_service.config import CAMERAS
from planner_service.demo.drive import drive_episode
from planner_service.mcap import open_recorder
from planner_service.mcap.demo_log import make_demo_log
from planner_service.mcap.logio import (LogError, LogWriter, compressed_image, decoder_factories, log_entry, ns,
                                        poses_array, read_messages)
from planner_service.mcap.record import episode_path, write_vehicle_tick
from planner_service.mcap.render import render
from planner_service.mcap.replay import group_ticks, replay
from planner_service.mcap.topics import (DEFAULT_CAMERA_TOPICS, EGO_STATE_SCHEMA, EGO_TOPIC, EXPLAIN_TOPIC,
                                         LOG_TOPIC, STATUS_TOPIC, TRAJECTORY_TOPIC, camera_topic, camera_topics)
from planner_service.samples import sample_images

SEED = 3_000_000
EGO = {"command": "straight", "velocity": [8.0, 0.0], "acceleration": [0.0, 0.0]}
LOGGED_EGO = {**EGO, "frame_id": "base_link"}  # a vehicle's own field beside the service's: not sent
# The schema each topic of the service's files is written with, and the Foxglove class that decodes it.
FOXGLOVE = {"foxglove.CompressedImage": CompressedImage, "foxglove.PosesInFrame": PosesInFrame,
            "foxglove.FrameTransform": FrameTransform, "foxglove.SceneUpdate": SceneUpdate, "foxglove.Log": Log}


def read_back(path) -> dict[str, list]:
    """topic -> [(log_time, decoded)] of a whole file, through the mcap reader: protobuf messages decoded with
    the Foxglove class of their schema's name (and checked against the reader's own decoding), JSON parsed."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=decoder_factories())
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            if channel.message_encoding == "protobuf":
                decoded_fox = FOXGLOVE[schema.name].FromString(message.data)
                assert decoded_fox.SerializeToString() == decoded.SerializeToString()
                decoded = decoded_fox
            else:
                assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


def plans(path) -> dict[int, np.ndarray]:
    return {t: poses_array(m) for t, m in read_back(path).get(TRAJECTORY_TOPIC, [])}


def small_log(path, ticks, drop=None, skew_s=0.0, topics=None, chunk_size=1 << 20):
    """A log of small JPEGs: `ticks` timestamps (s); camera i's frame `i * skew_s` late; `drop` {tick: camera}."""
    topics = topics or DEFAULT_CAMERA_TOPICS
    with LogWriter(path, chunk_size=chunk_size) as w:
        for k, t in enumerate(ticks):
            w.write_json(EGO_TOPIC, EGO_STATE_SCHEMA, LOGGED_EGO, ns(t))
            images = sample_images(96, 54, per_frame=False, seed=k)
            for i, camera in enumerate(CAMERAS):
                if (drop or {}).get(k) != camera:
                    t_cam = ns(t + i * skew_s)
                    w.write(topics[camera], compressed_image(t_cam, camera, images[camera]), t_cam)
    return path


@pytest.fixture(scope="module")
def client(served):
    with PlannerClient(served.url, timeout=30.0) as c:
        yield c


@pytest.fixture(scope="module")
def drive(client, tmp_path_factory):
    """One recorded drive of 5 ticks: the expert drives while the service fills its history (ticks 0-2), the plans
    from tick 3 on (tick 3's frame is still the expert's)."""
    out = tmp_path_factory.mktemp("drive")
    with open_recorder(out / "drive.mcap", 0, 1) as recorder:
        drive_episode(client, SEED, 1.0, "drive-car", out, 0, timeout_ms=10_000, recorder=recorder)
    return out / "drive.mcap", json.loads((out / "episode-0.json").read_text())


@pytest.fixture(scope="module")
def demo_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("demo") / "demo.mcap"
    assert make_demo_log(path, seconds=2.5, seed=SEED) == 5
    return path


def test_a_replayed_drive_recording_gets_the_plans_drive_got(drive, client, tmp_path):
    path, episode = drive
    summary = replay(path, "", tmp_path / "plans.mcap", seed=SEED, client=client, timeout_ms=10_000, explain=True)
    assert summary["ticks"] == summary["planned"] == len(episode["ticks"]) == 5
    shares = [read_back(p)[EXPLAIN_TOPIC] for p in (path, tmp_path / "plans.mcap")]  # drive asks for them too
    assert len(shares[0]) == 5 and shares[0] == shares[1]
    got, want = plans(tmp_path / "plans.mcap"), plans(path)
    assert sorted(got) == sorted(want) == [ns(t["t"]) for t in episode["ticks"]]  # on the log's clock
    for t in want:
        np.testing.assert_array_equal(got[t], want[t])
    np.testing.assert_allclose([got[t] for t in sorted(got)], [t["plan"] for t in episode["ticks"]], atol=5e-4)


def test_a_demo_log_replays_and_its_expert_ticks_get_the_plans_drive_got(demo_log, drive, client, tmp_path):
    summary = replay(demo_log, "", tmp_path / "plans.mcap", seed=SEED, client=client, timeout_ms=10_000,
                     with_inputs=True)
    assert summary["ticks"] == summary["planned"] == 5 and summary["refused"] == 0
    got, driven = plans(tmp_path / "plans.mcap"), plans(drive[0])
    # the expert drives the first history ticks in both: the same frames, ego states, timestamps and seeds
    for t in sorted(driven)[:4]:
        np.testing.assert_array_equal(got[t], driven[t])
    topics = read_back(tmp_path / "plans.mcap")
    assert {camera_topic(c) for c in CAMERAS} <= set(topics) and len(topics[EGO_TOPIC]) == 5  # --with-inputs
    status = [m for _, m in topics[STATUS_TOPIC]]
    assert [s["history_frames"] for s in status] == [1, 2, 3, 4, 4] and [s["seed"] for s in status] == \
        [SEED + k for k in range(5)]


def test_every_written_file_decodes_with_the_foxglove_schemas(drive, demo_log):
    recorded = read_back(drive[0])
    assert set(recorded) >= {*DEFAULT_CAMERA_TOPICS.values(), EGO_TOPIC, "/tf", "/scene", TRAJECTORY_TOPIC,
                             "/expert/trajectory", "/planner/timing", LOG_TOPIC}
    assert len(recorded["/planner/timing"]) == 5 and recorded["/tf"][0][1].child_frame_id == "base_link"
    first_scene = recorded["/scene"][0][1]
    assert {e.id for e in first_scene.entities} == {"road", "traffic", "ego"}
    assert all(len(e.lines) >= 2 for e in first_scene.entities if e.id == "road")
    assert recorded[camera_topic("front")][0][1].format == "jpeg"
    log = read_back(demo_log)
    assert set(log) == {*DEFAULT_CAMERA_TOPICS.values(), EGO_TOPIC}  # a vehicle's recording: cameras, ego motion
    assert [t for t, _ in log[EGO_TOPIC]] == [ns(0.5 * k) for k in range(5)]


def test_cameras_on_other_topics_are_mapped_and_an_unmapped_log_names_the_missing_topic(client, tmp_path):
    topics = {c: f"/vehicle/{c}/image/compressed" for c in CAMERAS}
    path = small_log(tmp_path / "log.mcap", [0.0, 0.5, 1.0], topics=topics)
    with pytest.raises(LogError, match="camera front_left's topic /cam/front_left/compressed is not in the log"):
        replay(path, "", tmp_path / "none.mcap", client=client)
    (_, entry), = read_back(tmp_path / "none.mcap")[LOG_TOPIC]  # a valid MCAP that says why it holds no plan
    assert entry.level == Log.ERROR and "/cam/front_left/compressed" in entry.message
    overrides = [f"{c}={t}" for c, t in topics.items()]
    summary = replay(path, "", tmp_path / "plans.mcap", cameras=camera_topics(overrides), client=client, rate=4.0)
    assert summary["planned"] == 3 and summary["seconds"] >= 1.0 / 4  # --rate 4: the log's 1 s in a quarter
    with pytest.raises(ValueError, match="unknown camera"):
        camera_topics(["bonnet=/x"])


def _ticks(path, **kw):
    camera_of = {t: c for c, t in DEFAULT_CAMERA_TOPICS.items()}
    return list(group_ticks(read_messages(path, [*camera_of, EGO_TOPIC]), camera_of, **kw))


def test_camera_skew_within_the_tolerance_makes_one_tick_and_beyond_it_splits_the_tick(client, tmp_path):
    path = small_log(tmp_path / "skew.mcap", [0.0, 0.5, 1.0], skew_s=0.016)  # the last camera 80 ms late
    ticks = _ticks(path)  # default tolerance 0.1 s
    assert [len(t.images) for t in ticks] == [6, 6, 6] and [t.t_ns for t in ticks] == [0, ns(0.5), ns(1.0)]
    assert all(t.ego_state == EGO for t in ticks)
    split = _ticks(path, tolerance_s=0.04)
    assert [len(t.images) for t in split] == [3, 3, 3]  # the late half opens no tick of its own (between slots)
    summary = replay(path, "", tmp_path / "plans.mcap", client=client)
    assert summary["planned"] == 3 and summary["refused"] == 0


def test_ticks_stream_out_before_the_log_is_read_whole(tmp_path):
    path = small_log(tmp_path / "log.mcap", [0.0, 0.5, 1.0, 1.5])
    camera_of = {t: c for c, t in DEFAULT_CAMERA_TOPICS.items()}
    seen = []

    def counted():
        for m in read_messages(path, [*camera_of, EGO_TOPIC]):
            seen.append(m)
            yield m

    first = next(group_ticks(counted(), camera_of))
    # tick 0 is out once the next tick's first frame is read: its ego state + 6 frames, the next ego state + 1
    assert len(first.images) == 6 and len(seen) == 9 < 4 * 7


def test_a_faster_camera_log_is_subsampled_to_the_planners_2_hz(tmp_path):
    path = small_log(tmp_path / "fast.mcap", [0.1 * k for k in range(16)])
    assert [t.t_ns for t in _ticks(path, tolerance_s=0.05)] == [ns(0.0), ns(0.5), ns(1.0), ns(1.5)]


def test_a_missing_camera_and_a_gap_are_met_as_the_service_meets_them(client, tmp_path):
    path = small_log(tmp_path / "log.mcap", [0.0, 0.5, 1.0, 1.5, 5.0, 5.5], drop={2: "rear"})
    summary = replay(path, "", tmp_path / "plans.mcap", client=client)
    assert summary == {**summary, "ticks": 6, "planned": 5, "refused": 1, "resets": 1}
    out = read_back(tmp_path / "plans.mcap")
    warnings = [(t, m.message) for t, m in out[LOG_TOPIC] if m.level == Log.WARNING]
    assert len(warnings) == 1 and warnings[0][0] == ns(1.0)
    assert "missing_image" in warnings[0][1] and "cameras without a frame: rear" in warnings[0][1]
    status = {t: m for t, m in out[STATUS_TOPIC]}
    assert ns(1.0) not in status and status[ns(1.5)]["history_frames"] == 3  # the refused frame never entered
    assert status[ns(5.0)]["history_reset"] and status[ns(5.0)]["history_frames"] == 1  # the gap: afresh
    assert status[ns(5.5)]["history_frames"] == 2 and not status[ns(5.5)]["history_reset"]


def test_a_corrupt_chunk_names_its_topics_and_leaves_a_valid_partial_output(client, tmp_path):
    path = small_log(tmp_path / "log.mcap", [0.0, 0.5, 1.0, 1.5], chunk_size=20_000)
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.message_start_time)
    bad = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    middle = bad.chunk_start_offset + bad.chunk_length // 2
    data[middle:middle + 64] = bytes(64)
    path.write_bytes(bytes(data))
    with pytest.raises(LogError, match=r"corrupt.*holding topics /cam/") as err:
        replay(path, "", tmp_path / "plans.mcap", client=client)
    assert f"byte {bad.chunk_start_offset}" in str(err.value)
    out = read_back(tmp_path / "plans.mcap")  # the plans before the bad chunk, in a finished file
    assert 0 < len(out.get(TRAJECTORY_TOPIC, [])) < 4
    assert any(m.level == Log.ERROR and "corrupt" in m.message for _, m in out[LOG_TOPIC])


def test_an_unknown_camera_schema_is_refused_naming_the_topic(client, tmp_path):
    path = tmp_path / "log.mcap"
    with LogWriter(path) as w:
        write_vehicle_tick(w, 0, sample_images(96, 54, per_frame=False), EGO)
        w.write_json("/cam/rear/compressed_raw", {"title": "acme.Image"}, {"pixels": []}, 0)
    with pytest.raises(LogError, match=r"topic /cam/rear/compressed_raw \(camera rear\) has schema 'acme.Image'"):
        replay(path, "", tmp_path / "plans.mcap", cameras=camera_topics(["rear=/cam/rear/compressed_raw"]),
               client=client)
    out = read_back(tmp_path / "plans.mcap")
    assert list(out) == [LOG_TOPIC] and "/cam/rear/compressed_raw" in out[LOG_TOPIC][0][1].message
    with LogWriter(path) as w:  # an ego-state topic that is not JSON
        write_vehicle_tick(w, 0, sample_images(96, 54, per_frame=False), EGO)
        w.write("/odom", log_entry(0, "INFO", "not an ego state"), 0)
    with pytest.raises(LogError, match=r"topic /odom holds 'foxglove.Log' in 'protobuf', not a JSON ego state"):
        replay(path, "", tmp_path / "plans.mcap", ego_topic="/odom", client=client)


ROS2_COMPRESSED_IMAGE = """std_msgs/Header header
string format
uint8[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


def test_a_ros2_log_of_sensor_msgs_compressed_images_replays(client, tmp_path):
    path = tmp_path / "ros2.mcap"
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", ROS2_COMPRESSED_IMAGE)
        json_writer = w._writer  # the ego state goes beside the ROS 2 images as the service's JSON message
        ego = json_writer.register_schema("planner.EgoState", "jsonschema", json.dumps(EGO_STATE_SCHEMA).encode())
        ego_channel = json_writer.register_channel(EGO_TOPIC, "json", ego)
        for k, t in enumerate([0.0, 0.5]):
            json_writer.add_message(ego_channel, ns(t), json.dumps(EGO).encode(), ns(t))
            for camera, data in sample_images(96, 54, per_frame=False, seed=k).items():
                msg = {"header": {"stamp": {"sec": 100, "nanosec": ns(t)}, "frame_id": camera}, "format": "jpeg",
                       "data": data}
                w.write_message(camera_topic(camera), schema, msg, log_time=ns(t) + 1000, publish_time=ns(t))
        w.finish()
    summary = replay(path, "", tmp_path / "plans.mcap", client=client)
    assert summary["planned"] == 2
    assert sorted(plans(tmp_path / "plans.mcap")) == [ns(100.0), ns(100.5)]  # the header stamps, not log times


def test_drive_records_one_file_per_episode():
    assert episode_path("runs/d.mcap", 0, 1).name == "d.mcap"
    assert [episode_path("runs/d.mcap", i, 2).name for i in range(2)] == ["d-0.mcap", "d-1.mcap"]
    with open_recorder(None, 0, 1) as recorder:
        assert recorder is None


def test_the_attention_shares_are_written_when_the_answer_carries_them(client, tmp_path):
    path = small_log(tmp_path / "log.mcap", [0.0, 0.5])
    replay(path, "", tmp_path / "plain.mcap", client=client)
    assert EXPLAIN_TOPIC not in read_back(tmp_path / "plain.mcap")  # not asked, not sent, not written
    replay(path, "", tmp_path / "explained.mcap", client=client, explain=True)
    shares = [m for _, m in read_back(tmp_path / "explained.mcap")[EXPLAIN_TOPIC]]
    assert len(shares) == 2 and set(shares[0]) == {*CAMERAS, "state", "actions"}
    assert sum(shares[0].values()) == pytest.approx(1.0, abs=1e-3)


def _layout_topics(node) -> set[str]:
    """Every topic a Foxglove layout's panels name."""
    if isinstance(node, dict):
        found = {v for k, v in node.items() if k in ("imageTopic", "topicToRender") and isinstance(v, str)}
        found |= {k for k in node.get("topics", {})} if isinstance(node.get("topics"), dict) else set()
        found |= {v["value"].split(".")[0] for v in node.get("paths", []) if isinstance(v, dict)}
        return found.union(*(_layout_topics(v) for v in node.values()))
    if isinstance(node, list):
        return set().union(*(_layout_topics(v) for v in node))
    return set()


def test_the_foxglove_layout_shows_topics_a_recorded_drive_has_and_the_rendering_draws_them(drive, tmp_path):
    layout = json.loads((Path(__file__).parents[1] / "deploy" / "foxglove-layout.json").read_text())
    panels = set(layout["configById"])
    assert sum(p.startswith("Image!") for p in panels) == 6 and {"3D!scene", "Plot!timing", "Plot!explain"} <= panels
    named = _layout_topics(layout["configById"])
    assert {camera_topic(c) for c in CAMERAS} <= named and "/planner/timing" in named
    assert named <= set(read_back(drive[0]))
    png = render(drive[0], tmp_path / "drive.png")
    img = cv2.imread(str(png))
    assert img.shape[:2] == (2 * 225 + 420 + 26, 3 * 400) and img.std() > 20


def test_the_commands_write_a_log_replay_it_and_exit_1_naming_what_is_wrong(served, tmp_path, capsys):
    log, plans_out = str(tmp_path / "demo.mcap"), str(tmp_path / "plans.mcap")
    assert cli_main(["make-demo-log", log, "--seconds", "1", "--width", "96", "--height", "54"]) == 0
    assert json.loads(capsys.readouterr().out) == {"out": log, "ticks": 2}
    assert cli_main(["replay", log, "--url", served.url, "--out", plans_out, "--seed", "7"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["planned"] == 2 and [m["seed"] for _, m in read_back(plans_out)[STATUS_TOPIC]] == [7, 8]
    argv = ["replay", log, "--url", served.url, "--out", plans_out, "--camera", "rear=/cam/rear/raw"]
    assert cli_main(argv) == 1
    assert "camera rear's topic /cam/rear/raw is not in the log" in capsys.readouterr().err
