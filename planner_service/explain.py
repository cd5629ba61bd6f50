"""Where the action tokens look: their attention mass on the state, each camera x reference latent frame, and
themselves, from the action queries and the keys the deployed path already holds.

Key groups (docs/design.md#tokens-and-the-action-centered-mask): an action query of the cached path attends the
keys [S, V_ref, A] of its layer's `PrefixCache` rows. V_ref is Wan's token grid (f, h, w) flattened row-major
(`dit.patchify`), and the mosaic puts the views side by side in `cfg.cameras` order, so a video token's camera is
its column w // (token width / cameras) and its frame is f. `key_groups` writes that map once:

    group 0                      the state tokens S
    group 1 + c * F + f          camera c (cfg.cameras order), reference latent frame f (F = ref_latent_frames)
    group 1 + cameras * F        the action tokens A

`group_shares` turns attention probabilities over those keys into one share per group (averaged over heads and
action queries: each set sums to 1); `layer_shares` computes the probabilities from the queries and the cached
keys (softmax(q k^T / sqrt(Dh)), float32: the kernels' attention gives outputs, never probabilities);
`attention_answer` is the JSON form an answer carries.

What it does not know: HTTP, the engine's modes, how the queries were obtained (`SVWAM.action_velocity`'s
`queries`). Shapes: q (B, H, A, Dh), k (B, H, T, Dh) with T = prefix_tokens + action_tokens.
"""

from __future__ import annotations

import torch
from torch import Tensor

from planner_service.config import PlannerConfig, require
from planner_service.model.sv_wam import PrefixCache

EXPLAIN_LAYERS = "layers"  # a request's `explain` value that adds the per-layer shares


def num_groups(cfg: PlannerConfig) -> int:
    return 2 + len(cfg.cameras) * cfg.ref_latent_frames


def key_groups(cfg: PlannerConfig, device="cpu") -> Tensor:
    """(prefix_tokens + action_tokens,) long: each key's group (state, camera x reference frame, actions)."""
    n_cam, frames = len(cfg.cameras), cfg.ref_latent_frames
    th, tw = cfg.token_hw
    require(tw % n_cam == 0, f"a token row of {tw} columns does not split into {n_cam} camera views")
    f, _, w = torch.meshgrid(torch.arange(frames), torch.arange(th), torch.arange(tw), indexing="ij")
    video = 1 + (w // (tw // n_cam)) * frames + f  # (F, th, tw) -> camera-major group index
    return torch.cat([torch.zeros(cfg.history, dtype=torch.long), video.reshape(-1),
                      torch.full((cfg.action_tokens,), num_groups(cfg) - 1, dtype=torch.long)]).to(device)


def group_shares(probs: Tensor, groups: Tensor, count: int) -> Tensor:
    """probs (B, H, A, T) attention of the action queries over T keys -> (B, count): the mass on each key group,
    averaged over heads and queries."""
    mass = probs.float().mean(dim=(1, 2))  # (B, T)
    return torch.zeros(mass.shape[0], count, device=mass.device).index_add_(1, groups, mass)


def layer_shares(queries: list[Tensor], cache: PrefixCache, groups: Tensor, count: int) -> Tensor:
    """One action step's shares per layer (B, layers, count): queries[i] (B, H, A, Dh) of layer i against that
    layer's cached keys [S, V_ref, A] (the step's own action keys included, as it attended them)."""
    end = groups.shape[0]
    out = []
    for i, q in enumerate(queries):
        k = cache.k[i, :q.shape[0], :, :end]  # (B, H, T, Dh)
        scores = q.float() @ k.float().transpose(-1, -2) * q.shape[-1] ** -0.5  # (B, H, A, T)
        out.append(group_shares(scores.softmax(-1), groups, count))
    return torch.stack(out, dim=1)


def share_fields(shares: Tensor, cfg: PlannerConfig) -> dict:
    """shares (groups,) -> {"state": s, "actions": a, "cameras": {camera: [one share per reference frame]}}."""
    s = shares.tolist()
    frames = cfg.ref_latent_frames
    cameras = {cam: s[1 + c * frames:1 + (c + 1) * frames] for c, cam in enumerate(cfg.cameras)}
    return {"state": s[0], "actions": s[-1], "cameras": cameras}


def attention_answer(shares: Tensor, cfg: PlannerConfig, layers: bool = False) -> dict:
    """One request's shares (steps, layers, groups) -> the answer's `attention`: per Euler step the shares averaged
    over layers, and with `layers` each layer's too."""
    steps = []
    for step in shares:  # (layers, groups)
        entry = share_fields(step.mean(0), cfg)
        if layers:
            entry["layers"] = [share_fields(layer, cfg) for layer in step]
        steps.append(entry)
    return {"steps": steps}


def camera_totals(attention: dict) -> dict[str, float]:
    """Each camera's share summed over its frames, averaged over the steps (the bar chart's and the tables' figure)."""
    steps = attention["steps"]
    cams = steps[0]["cameras"]
    return {cam: sum(sum(s["cameras"][cam]) for s in steps) / len(steps) for cam in cams}
