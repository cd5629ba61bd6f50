import math

import numpy as np
import pytest
import torch

from planner_service.config import preset
from planner_service.geometry import (
    compose_se2,
    denormalize_actions,
    integrate_se2,
    normalize_actions,
    normalize_state,
    wrap_angle,
)

CFG = preset("tiny")


def _sequential(actions: torch.Tensor) -> torch.Tensor:
    """Reference: compose the K steps one by one from the identity pose."""
    pose = torch.zeros(actions.shape[:-2] + (3,), dtype=actions.dtype)
    out = []
    for k in range(actions.shape[-2]):
        pose = compose_se2(pose, actions[..., k, :])
        out.append(pose)
    return torch.stack(out, dim=-2)


def test_constant_speed_straight_line_advances_along_x():
    v, dt = 4.0, 0.5
    actions = torch.tensor([[v * dt, 0.0, 0.0]] * 12, dtype=torch.float64)
    poses = integrate_se2(actions)
    k = torch.arange(1, 13, dtype=torch.float64)
    torch.testing.assert_close(poses[:, 0], v * dt * k)
    assert torch.all(poses[:, 1:] == 0)


def test_constant_yaw_rate_arc_matches_closed_form():
    # Each step is an exact chord of a circle of radius R: turning by w over arc length R w gives the
    # ego-frame increment (R sin w, R (1 - cos w), w); the k-th pose is (R sin kw, R (1 - cos kw), kw).
    radius, w = 10.0, math.radians(6.0)
    step = torch.tensor([radius * math.sin(w), radius * (1 - math.cos(w)), w], dtype=torch.float64)
    poses = integrate_se2(step.expand(12, 3))
    kw = w * torch.arange(1, 13, dtype=torch.float64)
    expected = torch.stack([radius * torch.sin(kw), radius * (1 - torch.cos(kw)), kw], dim=-1)
    torch.testing.assert_close(poses, expected, atol=1e-12, rtol=0)


def test_full_circle_returns_to_start_with_wrapped_heading():
    n, radius = 60, 5.0
    w = 2 * math.pi / n
    step = torch.tensor([radius * math.sin(w), radius * (1 - math.cos(w)), w], dtype=torch.float64)
    poses = integrate_se2(step.expand(n, 3))
    assert abs(poses[-1, 0]) < 1e-9 and abs(poses[-1, 1]) < 1e-9
    assert abs(wrap_angle(poses[-1, 2])) < 1e-9
    assert torch.all(poses[:, 2] > -math.pi) and torch.all(poses[:, 2] <= math.pi)


def test_vectorized_integration_equals_sequential_composition():
    g = torch.Generator().manual_seed(1)
    actions = torch.randn(5, 12, 3, generator=g, dtype=torch.float64)
    actions[..., 2] *= 2.0  # large turns, so headings wrap along the way
    torch.testing.assert_close(integrate_se2(actions), _sequential(actions), atol=1e-12, rtol=0)


def test_composition_is_associative():
    g = torch.Generator().manual_seed(2)
    a, b, c = (torch.randn(7, 3, generator=g, dtype=torch.float64) * 3 for _ in range(3))
    left = compose_se2(compose_se2(a, b), c)
    right = compose_se2(a, compose_se2(b, c))
    torch.testing.assert_close(left[..., :2], right[..., :2], atol=1e-12, rtol=0)
    # Headings agree modulo 2 pi (both are wrapped; compare on the circle).
    assert torch.all(wrap_angle(left[..., 2] - right[..., 2]).abs() < 1e-12)


def test_identity_is_neutral_for_composition():
    pose = torch.tensor([1.5, -2.0, 0.7], dtype=torch.float64)
    ident = torch.zeros(3, dtype=torch.float64)
    torch.testing.assert_close(compose_se2(pose, ident), pose)
    torch.testing.assert_close(compose_se2(ident, pose), pose)


def test_translation_is_applied_in_the_previous_pose_frame():
    facing_left = torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64)
    forward = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(compose_se2(facing_left, forward), torch.tensor([0.0, 1.0, math.pi / 2],
                                                                               dtype=torch.float64))


def test_heading_wrap_is_half_open_minus_pi_to_pi():
    x = torch.tensor([math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 0.0, math.pi + 0.1, -math.pi - 0.1],
                     dtype=torch.float64)
    w = wrap_angle(x)
    assert w[0] == math.pi  # exactly pi stays pi
    assert w[1] == math.pi  # -pi maps to pi
    assert w[2] == pytest.approx(math.pi) and w[3] == pytest.approx(math.pi)
    assert w[4] == 0.0
    assert w[5] == pytest.approx(-math.pi + 0.1) and w[6] == pytest.approx(math.pi - 0.1)
    assert torch.all(w > -math.pi) and torch.all(w <= math.pi)


def test_action_normalization_round_trips_without_clipping():
    g = torch.Generator().manual_seed(3)
    a_norm = torch.randn(4, 12, 3, generator=g, dtype=torch.float64) * 3  # well outside [-1, 1]
    torch.testing.assert_close(normalize_actions(denormalize_actions(a_norm, CFG), CFG), a_norm)
    lo = torch.tensor(CFG.action_min, dtype=torch.float64)
    hi = torch.tensor(CFG.action_max, dtype=torch.float64)
    torch.testing.assert_close(normalize_actions(lo, CFG), -torch.ones(3, dtype=torch.float64))
    torch.testing.assert_close(normalize_actions(hi, CFG), torch.ones(3, dtype=torch.float64))
    torch.testing.assert_close(denormalize_actions(torch.zeros(3), CFG), ((lo + hi) / 2).float())


def test_state_normalization_maps_bounds_and_clips_outside_keeping_one_hot():
    lo, hi = list(CFG.state_min), list(CFG.state_max)
    raw = torch.tensor([
        [0, 1, 0, 0] + lo,
        [1, 0, 0, 0] + hi,
        [0, 0, 0, 1] + [h + 10 for h in hi],
        [0, 0, 1, 0] + [v - 10 for v in lo],
        [0, 0, 1, 0] + [(a + b) / 2 for a, b in zip(lo, hi)],
    ], dtype=torch.float64)
    out = normalize_state(raw, CFG)
    assert torch.equal(out[:, :4], raw[:, :4])
    torch.testing.assert_close(out[0, 4:], -torch.ones(4, dtype=torch.float64))
    torch.testing.assert_close(out[1, 4:], torch.ones(4, dtype=torch.float64))
    assert torch.equal(out[2, 4:], torch.ones(4, dtype=torch.float64))
    assert torch.equal(out[3, 4:], -torch.ones(4, dtype=torch.float64))
    torch.testing.assert_close(out[4, 4:], torch.zeros(4, dtype=torch.float64))


def test_default_bounds_are_the_config_bounds():
    raw = torch.randn(3, 4, 8)
    assert torch.equal(normalize_state(raw), normalize_state(raw, CFG))
    assert torch.equal(denormalize_actions(raw[..., :3]), denormalize_actions(raw[..., :3], CFG))


def test_batch_shapes_are_preserved_and_batches_are_independent():
    g = torch.Generator().manual_seed(4)
    actions = torch.randn(2, 3, 12, 3, generator=g)
    poses = integrate_se2(actions)
    assert poses.shape == (2, 3, 12, 3)
    torch.testing.assert_close(poses[1, 2], integrate_se2(actions[1, 2]))
    assert normalize_state(torch.zeros(2, 3, 4, 8)).shape == (2, 3, 4, 8)
    assert denormalize_actions(torch.zeros(5, 12, 3)).shape == (5, 12, 3)


def test_numpy_inputs_are_accepted():
    actions = np.tile(np.array([[1.0, 0.0, 0.0]]), (12, 1))
    poses = integrate_se2(actions)
    assert isinstance(poses, torch.Tensor) and poses.dtype == torch.float64
    assert poses[-1, 0].item() == 12.0


def test_wrong_last_dimension_is_refused_with_the_shape():
    with pytest.raises(ValueError, match="last dimension 8"):
        normalize_state(torch.zeros(4, 7))
    with pytest.raises(ValueError, match="last dimension 3"):
        integrate_se2(torch.zeros(12, 2))
