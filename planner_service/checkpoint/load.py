"""Loading a verified checkpoint: its tensors (`read_state_dict`) or an eval-mode SVWAM (`load_checkpoint`).

Loading builds the model on the meta device, reads each wanted tensor straight from the safetensors file
(memory-mapped, zero-copy when dtype and device already match; one tensor at a time otherwise, so two full
copies never coexist) and assigns it with `load_state_dict(strict=True, assign=True)`. Video-branch tensors
are never read when only the action branch is loaded.

What it does not know: which dtype a device serves best (`planner.serving_dtype`; `planner.load_model` is the
service's recipe on top of this), images, the sampler.
"""

from __future__ import annotations

import logging
import os
from collections import defaultdict
from pathlib import Path
from typing import Callable, Iterable, Mapping

import torch
from safetensors import safe_open

from planner_service import kernels
from planner_service.checkpoint.format import (
    CheckpointError, CheckpointInfo, TensorEntry, check_branches, disk_dtype, is_video_key, parse_dtype)
from planner_service.checkpoint.read import open_checkpoint
from planner_service.config import dtype_name
from planner_service.model.sv_wam import SVWAM, cast_for_inference, held_key

log = logging.getLogger(__name__)


def read_state_dict(
    path: str | os.PathLike,
    branches: Iterable[str] = ("action",),
    device: str | torch.device = "cpu",
    dtype: str | torch.dtype | None = None,
    verify: bool = True,
    check_finite: bool = False,
) -> tuple[dict[str, torch.Tensor], CheckpointInfo]:
    """The verified tensors of `branches`, each placed straight into its dtype (see `disk_dtype`) on `device`.

    Tensors that keep their dtype on CPU are zero-copy views of the memory-mapped file (pages load on first
    touch); the others are read one at a time and converted, so at most one tensor's source bytes are held
    besides the result. Video-branch tensors are not read unless "video" is asked for.
    """
    path = Path(path)
    info, layout = open_checkpoint(path, verify)
    return _read_tensors(info, layout, branches, device, dtype, check_finite), info


def _read_tensors(info: CheckpointInfo, layout: Mapping[str, TensorEntry], branches: Iterable[str],
                  device: str | torch.device, dtype: str | torch.dtype | None,
                  check_finite: bool, keep: Callable[[str], bool] = lambda key: False) -> dict[str, torch.Tensor]:
    """The wanted tensors, cast to `dtype` (`disk_dtype`) except those `keep` names, read as stored."""
    path = info.path
    branches = check_branches(branches, path)
    if not set(branches) <= set(info.branches):
        raise CheckpointError(f"holds branches {list(info.branches)}, asked for {list(branches)}", path)
    wanted = [k for k in layout if "video" in branches or not is_video_key(k)]
    device, dtype = torch.device(device), parse_dtype(dtype)
    by_file: dict[str, list[str]] = defaultdict(list)
    for k in wanted:
        by_file[layout[k].file].append(k)
    sd: dict[str, torch.Tensor] = {}
    for fname, keys in sorted(by_file.items()):
        targets = {k: layout[k].dtype if keep(k) else disk_dtype(k, layout[k].dtype, dtype) for k in keys}
        zero_copy = device.type == "cpu" and all(targets[k] == layout[k].dtype for k in keys)
        with _safe_open(path / fname, backend="mmap" if zero_copy else "pread") as f:
            for k in keys:
                sd[k] = f.get_tensor(k).to(device=device, dtype=targets[k])
    if check_finite:  # after the cast: a float32 value beyond the bf16/fp16 range becomes Inf there
        for k, t in sd.items():
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                raise CheckpointError(f"holds NaN or Inf values (as {dtype_name(t.dtype)})", path, layout[k].file, k)
    return sd


def _safe_open(file: Path, backend: str):
    try:
        return safe_open(file, framework="pt", device="cpu", backend=backend)
    except TypeError:  # safetensors without the backend choice: its default is mmap
        return safe_open(file, framework="pt", device="cpu")


def load_checkpoint(
    path: str | os.PathLike,
    device: str | torch.device = "cpu",
    dtype: str | torch.dtype | None = None,
    branches: Iterable[str] = ("action",),
    verify: bool = True,
    check_finite: bool = False,
    prepare: bool = True,
    hold_bf16: bool = False,
) -> tuple[SVWAM, CheckpointInfo]:
    """Verify and load a checkpoint into an eval-mode SVWAM with `branches` on `device`.

    dtype None means the config's `dtype`; with bf16/fp16 the tensors `keep_fp32` names load as float32.
    `verify` checks every file's SHA-256 against the manifest (sizes, headers, keys, shapes and dtypes are
    always checked). `prepare` runs `model.prepare()` so the model is ready to serve. `hold_bf16`: with dtype
    float32 on CPU, the block weights a checkpoint stores in bf16 stay bf16 for the float32 model
    (`kernels.hold_bf16`: bitwise the same outputs, half their float32 memory, never widened whole), where it
    applies; else they are widened as the rest.
    """
    path = Path(path)
    branches = check_branches(branches, path)
    info, layout = open_checkpoint(path, verify)
    dtype = parse_dtype(dtype) or parse_dtype(info.config.dtype)
    hold = hold_bf16 and dtype == torch.float32 and torch.device(device).type == "cpu"
    keep = lambda key: hold and held_key(key) and layout[key].dtype == torch.bfloat16  # noqa: E731
    sd = _read_tensors(info, layout, branches, device, dtype, check_finite, keep)
    kept = any(keep(k) for k in sd)
    with torch.device("meta"):
        model = SVWAM(info.config, branches=branches)
    model.load_state_dict(sd, strict=True, assign=True)
    model.requires_grad_(False).eval()
    if kept:
        if (held := kernels.hold_bf16(model)):
            log.info("block weights held in bf16 for float32 compute (%.0f MB)", held / 2**20)
        else:
            cast_for_inference(model, dtype)  # where holding does not apply (no kernels): float32 throughout
    if prepare:
        model.prepare()
    log.info("loaded checkpoint %s (%s, sha256 %s, branches %s, %s on %s)", path, info.name, info.sha256[:12],
             list(branches), dtype_name(dtype), device)
    return model, info
