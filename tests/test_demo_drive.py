"""`drive` as a vehicle client: refused and late ticks ridden through on the last plan, files written however the
episode ends, one GIF palette (the ego keeps its colour), the legend."""

from __future__ import annotations

import json
import types

import httpx
import numpy as np
import pytest
from PIL import Image

from planner_service.client import PlannerError, PlannerTimeout
from planner_service.demo.drive import (EGO_COLOR, HELD_COLOR, PLAN_COLOR, bird_eye, drive_episode, held_plan,
                                        to_world)
from planner_service.demo.world import World

SEED = 3_000_001


class FakeService:
    """Answers the expert's straight-ahead plan at the current speed; the ticks in `refuse` raise instead."""

    def __init__(self, refuse: dict[int, Exception]):
        self.refuse, self.calls, self.ended = refuse, 0, 0

    def end_session(self, vehicle):
        self.ended += 1
        return True

    def plan_vehicle(self, vehicle, images, ego_state, timestamp, seed=None, timeout_ms=None, explain=False):
        assert len(images) == 6
        tick, self.calls = self.calls, self.calls + 1
        if tick in self.refuse:
            raise self.refuse[tick]
        v = ego_state["velocity"][0]
        poses = [types.SimpleNamespace(x=v * 0.5 * (i + 1), y=0.0, heading=0.0) for i in range(12)]
        timing = types.SimpleNamespace(model_dump=lambda: {"total": 10.0})
        return types.SimpleNamespace(trajectory=poses, timing_ms=timing, attention=None)


@pytest.fixture(scope="module")
def refused_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("drive")
    refuse = {1: PlannerError(503, "deadline", "no time"), 4: PlannerTimeout("late"),
              5: httpx.ConnectError("refused"), 6: PlannerError(429, "overloaded", "busy")}
    svc = FakeService(refuse)
    summary = drive_episode(svc, SEED, 2.5, "car", out, 0, timeout_ms=100)
    return out, summary, svc


def test_refused_and_late_ticks_are_ridden_through_and_counted(refused_run):
    out, summary, svc = refused_run
    record = json.loads((out / "episode-0.json").read_text())
    assert summary["ended"] == "completed" and summary["ticks"] == 3 + 5 == svc.calls
    assert summary["refused_ticks"] == 4 == record["refused_ticks"]
    reasons = [t.get("refused") for t in record["ticks"]]
    assert reasons == [None, "503 deadline", None, None, "timeout", "connection", "429 overloaded", None]
    # a refused driving tick follows the last answered plan's poses not yet due: one fewer each tick
    assert [len(t["plan"]) for t in record["ticks"][3:]] == [12, 11, 10, 9, 12]
    assert not summary["collision"] and not summary["off_road"] and summary["median_total_ms"] == 10.0
    assert svc.ended == 2 and (out / "episode-0.png").exists()


def test_the_gif_has_one_palette_and_the_ego_keeps_its_colour(refused_run):
    out, _, _ = refused_run
    gif = Image.open(out / "episode-0.gif")
    assert gif.n_frames == 8
    # a pixel of the ego's box in the bird's-eye view (right of the 960-pixel views), 0.75 m right of the paths
    # and 0.5 m behind the rear axle: the ego's colour in every frame
    ego_px = (960 + 183, 236)
    for i in range(gif.n_frames):
        gif.seek(i)
        assert gif.convert("RGB").getpixel(ego_px) == EGO_COLOR


def test_an_error_of_the_request_itself_ends_the_run_and_still_writes_the_files(tmp_path):
    svc = FakeService({5: PlannerError(400, "bad_request", "no")})
    with pytest.raises(PlannerError):
        drive_episode(svc, SEED, 5.0, "car", tmp_path, 3)
    record = json.loads((tmp_path / "episode-3.json").read_text())
    assert len(record["ticks"]) == 5 and record["ended"].startswith("error") and svc.ended == 2
    assert (tmp_path / "episode-3.png").exists() and (tmp_path / "episode-3.gif").exists()


def test_a_held_plan_is_the_last_plan_not_yet_due_in_the_current_frame_and_empty_after_its_horizon():
    ego0, ego1 = (10.0, 5.0, 0.3), (10.0 + 2 * np.cos(0.3), 5.0 + 2 * np.sin(0.3), 0.3)
    plan = np.array([[1.0 * (i + 1), 0.0, 0.0] for i in range(12)])
    held = held_plan(to_world(plan, ego0), 2, ego1)
    np.testing.assert_allclose(held, plan[2:] - [2.0, 0.0, 0.0], atol=1e-9)
    assert held_plan(None, 1, ego1).shape == (0, 3) and held_plan(to_world(plan, ego0), 12, ego1).shape == (0, 3)


def test_the_birds_eye_view_draws_a_refused_tick_and_the_legend():
    w = World(SEED)
    plan = np.array([[2.0 * (i + 1), 0.0, 0.0] for i in range(12)])
    answered, refused = bird_eye(w, plan, None), bird_eye(w, plan, None, refused="503 deadline")
    colors = lambda img: {tuple(c) for c in img.reshape(-1, 3)}  # noqa: E731
    assert HELD_COLOR in colors(answered) and PLAN_COLOR in colors(answered)  # the legend names both
    path = answered[:250]  # above the legend: the path itself
    assert PLAN_COLOR in colors(path) and HELD_COLOR not in colors(path)
    assert HELD_COLOR in colors(refused[:250]) and PLAN_COLOR not in colors(refused[45:250])
