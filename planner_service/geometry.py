"""State/action normalization and SE(2) accumulation of the planner's action tokens into poses.

What it does: maps raw ego states to the model's normalized state, maps the model's normalized actions back to
physical increments, and composes the increments into a trajectory. It does not know about the model, the
sampler or the wire format; it is pure tensor math (numpy arrays are accepted and returned as torch tensors).

Conventions:
- State `s = [c1, c2, c3, c4, vx, vy, ax, ay]`: a one-hot driving command, then velocity (m/s) and
  acceleration (m/s^2). The one-hot part is passed through unchanged; the continuous part is min-max mapped
  to [-1, 1] with `cfg.state_min/max` and clipped (states outside the training range saturate).
- Action `a = (dx, dy, dpsi)`: the ego motion over one 0.5 s step, expressed in the frame of the pose it
  starts from (metres, metres, radians). Normalized as `2 (a - a_min) / (a_max - a_min) - 1`, never clipped,
  so the inverse is exact for every value the model can produce.
- Poses `(x, y, heading)` are in the current rear-axle frame: x forward, y left, heading counter-clockwise
  from x, wrapped to (-pi, pi]. `Pose_k = Pose_{k-1} (*) a_k` where `(*)` is the composition of homogeneous
  transforms: translate by (dx, dy) in Pose_{k-1}'s frame, then rotate by dpsi. Pose_0 is the identity and
  is not returned; the K returned poses are the ends of the K action steps.
- With `cfg=None` the bounds are the paper's constants (the `PlannerConfig` defaults).
"""

from __future__ import annotations

import dataclasses
import math

import torch

from planner_service.config import PlannerConfig

_DEFAULTS = {f.name: f.default for f in dataclasses.fields(PlannerConfig)}


def _as_float(x) -> torch.Tensor:
    t = torch.as_tensor(x)
    return t if t.is_floating_point() else t.to(torch.float32)


def _bounds(cfg: PlannerConfig | None, lo: str, hi: str, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    vlo = getattr(cfg, lo) if cfg is not None else _DEFAULTS[lo]
    vhi = getattr(cfg, hi) if cfg is not None else _DEFAULTS[hi]
    return (torch.tensor(vlo, dtype=like.dtype, device=like.device),
            torch.tensor(vhi, dtype=like.dtype, device=like.device))


def _check_last_dim(x: torch.Tensor, n: int, what: str) -> None:
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"{what} must have last dimension {n}, got shape {tuple(x.shape)}")


# -- normalization -------------------------------------------------------------------------------------

def normalize_state(raw, cfg: PlannerConfig | None = None) -> torch.Tensor:
    """Raw ego states [..., 8] -> normalized [..., 8]: one-hot kept, continuous part to [-1, 1], clipped."""
    raw = _as_float(raw)
    n_cont = len(cfg.state_min if cfg is not None else _DEFAULTS["state_min"])
    _check_last_dim(raw, 4 + n_cont, "ego state")
    lo, hi = _bounds(cfg, "state_min", "state_max", raw)
    onehot, cont = raw[..., :-n_cont], raw[..., -n_cont:]
    cont = (2 * (cont - lo) / (hi - lo) - 1).clamp(-1.0, 1.0)
    return torch.cat([onehot, cont], dim=-1)


def normalize_actions(actions, cfg: PlannerConfig | None = None) -> torch.Tensor:
    """Physical actions [..., 3] (dx, dy, dpsi) -> normalized [..., 3], not clipped."""
    actions = _as_float(actions)
    _check_last_dim(actions, 3, "actions")
    lo, hi = _bounds(cfg, "action_min", "action_max", actions)
    return 2 * (actions - lo) / (hi - lo) - 1


def denormalize_actions(a_norm, cfg: PlannerConfig | None = None) -> torch.Tensor:
    """Normalized actions [..., 3] -> physical (dx m, dy m, dpsi rad) [..., 3]; exact inverse, not clipped."""
    a_norm = _as_float(a_norm)
    _check_last_dim(a_norm, 3, "normalized actions")
    lo, hi = _bounds(cfg, "action_min", "action_max", a_norm)
    return (a_norm + 1) * 0.5 * (hi - lo) + lo


# -- SE(2) ---------------------------------------------------------------------------------------------

def wrap_angle(theta) -> torch.Tensor:
    """Wrap angles to (-pi, pi]: pi stays pi and -pi becomes pi."""
    theta = _as_float(theta)
    wrapped = math.pi - torch.remainder(math.pi - theta, 2 * math.pi)
    # remainder can round up to exactly 2 pi; keep the half-open interval.
    return torch.where(wrapped <= -math.pi, wrapped + 2 * math.pi, wrapped)


def compose_se2(a, b) -> torch.Tensor:
    """a (*) b for poses [..., 3] (x, y, heading): b is expressed in a's frame. Broadcasts; heading wrapped."""
    a, b = _as_float(a), _as_float(b)
    _check_last_dim(a, 3, "pose a")
    _check_last_dim(b, 3, "pose b")
    xa, ya, ta = a.unbind(-1)
    xb, yb, tb = b.unbind(-1)
    c, s = torch.cos(ta), torch.sin(ta)
    return torch.stack([xa + c * xb - s * yb, ya + s * xb + c * yb, wrap_angle(ta + tb)], dim=-1)


def integrate_se2(actions) -> torch.Tensor:
    """Physical actions [..., K, 3] -> poses [..., K, 3] (x, y, heading) in the starting rear-axle frame.

    Vectorized form of the sequential composition Pose_k = Pose_{k-1} (*) a_k from the identity: the heading
    before step k is the sum of the earlier dpsi, so each step's translation is rotated by that heading and
    the positions are a cumulative sum.
    """
    actions = _as_float(actions)
    _check_last_dim(actions, 3, "actions")
    if actions.ndim < 2:
        raise ValueError(f"actions must be [..., K, 3], got shape {tuple(actions.shape)}")
    dx, dy, dpsi = actions.unbind(-1)  # each (..., K)
    heading = torch.cumsum(dpsi, dim=-1)  # (..., K) heading after step k
    before = torch.cat([torch.zeros_like(heading[..., :1]), heading[..., :-1]], dim=-1)  # heading before step k
    c, s = torch.cos(before), torch.sin(before)
    x = torch.cumsum(c * dx - s * dy, dim=-1)
    y = torch.cumsum(s * dx + c * dy, dim=-1)
    return torch.stack([x, y, wrap_angle(heading)], dim=-1)  # (..., K, 3)
