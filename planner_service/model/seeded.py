"""Seeded random SV-WAM models: the one constructor behind tests, benchmarks, the demo checkpoint and training's init.

`seeded_model` builds on the meta device, casts there (so the weights materialize straight in `dtype`, float32
where `keep_fp32` says), draws them with `init_weights` (the same config, seed and branches always give the same
values: the draw runs in sorted parameter order), then either leaves them trainable (`inference=False`: training's
init, a checkpoint about to be written) or freezes, moves and prepares them for inference.

What it does not know: checkpoints (`checkpoint.make_demo_checkpoint` writes these weights), the planner's choice of
a serving dtype (`planner.serving_dtype`), images.
"""

from __future__ import annotations

import torch

from planner_service import kernels
from planner_service.config import PlannerConfig, torch_dtype
from planner_service.model.sv_wam import SVWAM, cast_for_inference, held_key, init_weights, keep_fp32


def seeded_model(cfg: PlannerConfig, seed: int = 0, *, branches: tuple[str, ...] = ("action", "video"),
                 dtype: str | torch.dtype = "float32", device: str | torch.device = "cpu",
                 stored: str | torch.dtype | None = None, inference: bool = True) -> SVWAM:
    """An SVWAM of `cfg` with `branches` and seeded random weights in `dtype` (either spelling) on `device`.

    stored: the weights rounded to that dtype's values first (those `keep_fp32` names stay), as a checkpoint stored
    in it and served in `dtype` holds them: a bf16 checkpoint served in float32 on a CPU without native bf16
    (`planner.serving_dtype`), whose block weights are then held in bf16 as the loader holds them
    (`kernels.hold_bf16`; drawn so, never whole in float32). inference: frozen, eval mode and prepared (ready for
    `Planner` or the engine); False leaves the model as drawn, trainable and in train mode.
    """
    dtype, device = torch_dtype(dtype), torch.device(device)
    stored = None if stored is None else torch_dtype(stored)
    hold = stored == torch.bfloat16 and dtype == torch.float32 and device.type == "cpu"
    with torch.device("meta"):
        model = SVWAM(cfg, branches)
    cast_for_inference(model, dtype)
    if hold:
        for name, p in model.named_parameters():
            if held_key(name):
                p.data = p.data.to(stored)
    init_weights(model, seed)
    if stored is not None:
        with torch.no_grad():
            for name, p in model.named_parameters():
                if p.is_floating_point() and p.dtype != stored and not keep_fp32(name):
                    p.copy_(p.to(stored))
    if hold and not kernels.hold_bf16(model):
        cast_for_inference(model, dtype)  # no kernels to hold them for: float32 throughout
    if not inference:
        return model.to(device)
    model.requires_grad_(False)
    return model.to(device).eval().prepare()
