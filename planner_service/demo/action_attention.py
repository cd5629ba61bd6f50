"""Where the action queries look: each DiT block's self-attention weights of the action tokens, read from the
model's own training forward (`SVWAM.training_velocity`) while it runs.

`velocity_and_attention` runs one action draw, no video, with the explicit mask tensor, and records the query and
key rows of every masked `scaled_dot_product_attention` call (the blocks' self-attention: the cross-attention has no
mask) under a `TorchFunctionMode`; the weights are softmax(q k^T / sqrt(Dh)) of the action rows over the keys they
may see, [S, V_ref, A]. Nothing in the model is replaced or patched. Used by
`benchmarks/experiments/demo_image_use.py` (does a demo checkpoint read its cameras?).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.overrides import TorchFunctionMode

from planner_service.model.sv_wam import SVWAM


class MaskedAttentionInputs(TorchFunctionMode):
    """Records (q, k, mask) of every `F.scaled_dot_product_attention` call with an attention mask."""

    def __init__(self):
        super().__init__()
        self.calls: list[tuple[Tensor, Tensor, Tensor]] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is F.scaled_dot_product_attention:
            mask = kwargs.get("attn_mask", args[3] if len(args) > 3 else None)
            if mask is not None:
                self.calls.append((args[0].detach(), args[1].detach(), mask))
        return func(*args, **kwargs)


@torch.no_grad()
def velocity_and_attention(model: SVWAM, state: Tensor, z_ref: Tensor, a_t: Tensor, t: float
                           ) -> tuple[Tensor, list[Tensor]]:
    """The action velocity (B, A, action_dim) of noisy actions a_t (B, A, action_dim) at flow time t (one draw, no
    video) and, per block, the action queries' attention weights (B, H, A, L_prefix + A) over [S, V_ref, A]."""
    b, lp = state.shape[0], model.cfg.prefix_tokens
    inputs = MaskedAttentionInputs()
    with inputs:
        v, _ = model.training_velocity(state, z_ref, a_t[:, None], torch.full((b, 1), t), mask="tensor")
    weights = []
    for q, k, mask in inputs.calls:  # q, k (B, H, L, Dh) of one block; mask (L, L)
        scores = q[:, :, lp:].float() @ k.float().transpose(-1, -2) * q.shape[-1] ** -0.5  # (B, H, A, L)
        weights.append(scores.masked_fill(~mask[lp:], float("-inf")).softmax(-1))
    return v[:, 0], weights
