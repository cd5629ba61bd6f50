"""The video-branch strip: a checkpoint's deploy form (branches ["action"]), and what the branch costs.

The video branch is `dit.head.*`, `vae.decoder.*`, `vae.conv2.*` (`sv_wam.VIDEO_BRANCH_PREFIXES`); serving never
reads it, so a deploy checkpoint leaves it out, optionally cast to a serving dtype.

What it does not know: serving, training, images.
"""

from __future__ import annotations

import os
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from planner_service.checkpoint.format import (
    BRANCHES, INDEX_FILE, CheckpointInfo, disk_dtype, expected_tensors, is_video_key, parse_dtype)
from planner_service.checkpoint.load import read_state_dict
from planner_service.checkpoint.read import open_checkpoint, read_config
from planner_service.checkpoint.write import save_checkpoint
from planner_service.config import PlannerConfig, dtype_name
from planner_service.model.sv_wam import VIDEO_BRANCH_PREFIXES


@dataclass
class StripReport:
    """What strip removed (by prefix) and kept: tensors, parameters, bytes."""

    removed: dict[str, dict[str, int]]
    kept: dict[str, int]
    info: CheckpointInfo | None = None

    def lines(self) -> list[str]:
        out = [f"removed {p:<14} {c['tensors']:6d} tensors {c['parameters']:>15,d} params {c['bytes']:>16,d} bytes"
               for p, c in self.removed.items()]
        k = self.kept
        out.append(f"kept    {'':<14} {k['tensors']:6d} tensors {k['parameters']:>15,d} params "
                   f"{k['bytes']:>16,d} bytes")
        return out


def strip_checkpoint(src: str | os.PathLike, dst: str | os.PathLike, dtype: str | torch.dtype | None = None,
                     shard_bytes: int | None = None) -> StripReport:
    """Write the deploy form of `src` (branches ["action"], optionally cast) to `dst`; report what went.

    shard_bytes None keeps the source's layout: one file stays one file, shards keep the largest shard's size.
    """
    src, dst = Path(src), Path(dst)
    info, layout = open_checkpoint(src, verify_hashes=True)
    removed = {p: {"tensors": 0, "parameters": 0, "bytes": 0} for p in VIDEO_BRANCH_PREFIXES}
    for key, e in layout.items():
        for p in VIDEO_BRANCH_PREFIXES:
            if key.startswith(p):
                removed[p]["tensors"] += 1
                removed[p]["parameters"] += e.numel
                removed[p]["bytes"] += e.nbytes
    if shard_bytes is None and (src / INDEX_FILE).exists():
        per_file: dict[str, int] = defaultdict(int)
        for e in layout.values():
            per_file[e.file] += e.nbytes
        shard_bytes = max(per_file.values())
    sd, _ = read_state_dict(src, ("action",), "cpu", dtype=None, verify=False)
    out = save_checkpoint(sd, info.config, dst, branches=("action",), trained=info.trained, shard_bytes=shard_bytes,
                          dtype=dtype, name=info.name, version=info.version,
                          training=read_config(src).get("training"))
    kept = {"tensors": out.tensors, "parameters": out.parameters, "bytes": out.bytes}
    return StripReport(removed=removed, kept=kept, info=out)


def branch_sizes(cfg: PlannerConfig, dtype: str | torch.dtype = "bfloat16") -> dict[str, Any]:
    """Parameters and bytes of the deployed (action) part and the video branch of `cfg`'s model, from the
    meta-device model: bytes as float32 and as a `dtype` deployment (keep_fp32 tensors stay float32)."""
    dtype = parse_dtype(dtype)
    expected, params = expected_tensors(cfg, BRANCHES)
    out: dict[str, Any] = {}
    for part in ("kept", "removed"):
        keys = [k for k in expected if is_video_key(k) == (part == "removed")]
        out[part] = {
            "tensors": len(keys),
            "parameters": sum(expected[k].numel for k in keys if k in params),
            "buffer_elements": sum(expected[k].numel for k in keys if k not in params),
            "bytes_float32": sum(expected[k].numel * 4 for k in keys),
            f"bytes_{dtype_name(dtype)}": sum(expected[k].numel * disk_dtype(k, torch.float32, dtype).itemsize
                                              for k in keys),
        }
    out["removed_by_prefix"] = {p: sum(expected[k].numel for k in expected if k.startswith(p))
                                for p in VIDEO_BRANCH_PREFIXES}
    return out
