"""The demo's evaluation: one image path for training, evaluation and serving, honest splits, the driving
metrics and the learned state-only baseline."""

from __future__ import annotations

import numpy as np
import pytest

from planner_service.config import preset
from planner_service.demo.cameras import Mosaics, Scene, jpeg_views, rig
from planner_service.demo.closed_loop import episode_score
from planner_service.demo.data import SPLITS, ego_state, sample_at, split_seeds
from planner_service.demo.metrics import aggregate, driving_metrics, swap_correlation, wilson
from planner_service.demo.road import Road
from planner_service.demo.state_baseline import StateOnlyPlanner
from planner_service.demo.world import Frame, expert_episode
from planner_service.preprocess import decode_camera_set
from planner_service.server.settings import Settings

DEMO, TINY = preset("demo"), preset("tiny")


def test_a_training_samples_mosaic_is_what_the_service_builds_from_the_rigs_jpegs():
    ep = expert_episode(split_seeds("validation", 1)[0], 16)
    sample = sample_at(ep, 3, DEMO)  # the data's default path
    scene, k = Scene(ep.road), 3
    # what `drive` posts for that tick, decoded as the service decodes a request (its default settings)
    served = decode_camera_set(jpeg_views(ep.frames[k], scene, rig()), DEMO, fast=Settings().fast_decode)
    assert np.array_equal(sample["mosaics"][-1], served)  # bit for bit
    direct = Mosaics(DEMO, "direct")(ep.frames[k], scene)
    assert direct.shape == served.shape and np.abs(direct.astype(int) - served).mean() > 1.0  # why the path matters


def test_the_splits_are_disjoint_keep_their_old_names_and_the_test_split_is_new():
    ranges = [set(split_seeds(s, 1000)) for s in SPLITS]
    assert sum(map(len, ranges)) == len(set().union(*ranges))
    assert split_seeds("eval", 3) == split_seeds("validation", 3) == [1_000_000, 1_000_001, 1_000_002]
    assert split_seeds("closed", 1) == split_seeds("validation_closed", 1) == [2_000_000]
    assert split_seeds("test", 1) == [4_000_000] and split_seeds("test_closed", 1) == [5_000_000]
    assert split_seeds("drive", 1) == [3_000_000]  # drive's default --seed


def _straight_scene(v: float = 10.0, command: str = "left") -> dict:
    """A straight 3-lane road, the ego in the middle lane at s = 50 heading along it."""
    road = Road(np.zeros(2000), lanes=3)
    frame = Frame(t=0.0, ego=(50.0, 0.0, 0.0), v=v, a=0.0, kappa=0.0, s=50.0, d=0.0, command=command,
                  cars=np.zeros((0, 3)), colors=np.zeros((0, 3), np.uint8))
    return {"road": road, "frame": frame, "command": command}


def _path(v: float, lateral: float, decel: float = 0.0) -> np.ndarray:
    """(12, 3) poses: speed v slowing by decel, moving `lateral` metres left linearly over 6 s."""
    t = np.arange(1, 13) * 0.5
    x = v * t - 0.5 * decel * t ** 2
    return np.stack([x, lateral * t / 6.0, np.zeros_like(t)], -1)


def test_driving_metrics_see_the_commanded_change_the_wrong_way_speed_and_braking():
    sc = [_straight_scene(), _straight_scene(), _straight_scene(command="straight"), _straight_scene()]
    gt = np.stack([_path(10, 3.5), _path(10, 3.5), _path(10, 0.0, decel=1.0), _path(10, 0.2)])
    pred = np.stack([_path(10, 3.0), _path(10, -1.5), _path(10, 0.8), _path(10, 2.0)])
    m = driving_metrics(pred, gt, sc, DEMO)
    assert m["lane_change_scenes"] == 2 and m["lane_change_right_way"] == 0.5 and m["lane_change_wrong_way"] == 0.5
    assert m["waiting_scenes"] == 1 and m["sideways_while_expert_waits_m"] == pytest.approx(2.0)
    assert m["straight_scenes"] == 1 and m["straight_lane_offset_4s_m"] == pytest.approx(0.8 * 4 / 6, abs=1e-6)
    assert m["braking_scenes"] == 1 and m["braking_overshoot_4s_m"] == pytest.approx(0.5 * 1.0 * 16, abs=1e-6)
    assert driving_metrics(gt, gt, sc, DEMO)["speed_error_4s_mps"] == 0.0


def test_the_image_swap_correlation_follows_the_images_scene():
    rng = np.random.default_rng(0)
    own, other = rng.normal(size=(20, 12, 3)), rng.normal(size=(20, 12, 3))
    c = swap_correlation(other + 0.01 * rng.normal(size=other.shape), own, other, 8)
    assert c["with_image_scene"] > 0.99 and abs(c["with_state_scene"]) < 0.6


def test_lane_change_completion_counts_where_the_expert_completes_and_the_failure_rate_has_its_interval():
    base = {"collision": False, "off_road": False, "lane_keeping": 1.0, "progress": 1.0, "progress_m": 1.0,
            "score": 1.0}
    eps = [{**base, "seed": 1, "lane_change_commanded": True, "lane_change_completed": True, "wrong_way": False},
           {**base, "seed": 2, "lane_change_commanded": True, "lane_change_completed": False, "wrong_way": True},
           {**base, "seed": 3, "lane_change_commanded": True, "lane_change_completed": False, "wrong_way": False},
           {**base, "seed": 4, "lane_change_commanded": False, "lane_change_completed": False, "wrong_way": False}]
    agg = aggregate(eps, 1.0, expert_completed={1: True, 2: True, 3: False, 4: False})
    assert agg["lane_change_episodes"] == 2 and agg["lane_change_completion"] == 0.5
    assert agg["wrong_way_rate"] == pytest.approx(1 / 3)
    # the command followed counts only where the expert could follow it: seed 3's change is not held against it
    scores = [episode_score(e, {1: True, 2: True, 3: False, 4: False}) for e in eps]
    assert scores == [1.0, pytest.approx(7 / 12), 1.0, 1.0]
    assert wilson(0, 100)[1] == pytest.approx(0.037, abs=1e-3) and wilson(5, 100) == pytest.approx([0.022, 0.112],
                                                                                                    abs=1e-3)


def test_the_state_only_baseline_is_deterministic_and_plans_in_the_planners_shapes():
    a, b = (StateOnlyPlanner(TINY, episodes=6, steps=60, hidden=32) for _ in range(2))
    ep = expert_episode(split_seeds("validation", 1)[0], 8)
    ego = np.stack([ego_state(f) for f in ep.frames[:4]])[None]
    pa, pb = a.plan(ego), b.plan(ego)
    assert pa.shape == (1, 12, 3) and np.array_equal(pa, pb) and a.samples == 6 * 24
    assert pa[0, -1, 0] > 0  # it drives forward
