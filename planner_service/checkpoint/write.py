"""Writing a checkpoint: tensors checked against the model first, shards planned, the directory made atomically.

The same tensors and arguments always give the same bytes (fixed JSON formatting and key order, state-dict
order in the shards), hence the same manifest and the same sha256.

What it does not know: where tensors come from (a model, a strip, a Wan release), serving.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Mapping

import torch
from safetensors.torch import save_file
from torch import nn

from planner_service.checkpoint.format import (
    BRANCHES, CONFIG_FILE, FORMAT_VERSION, INDEX_FILE, MANIFEST_FILE, SINGLE_FILE, CheckpointError, CheckpointInfo,
    TensorEntry, check_branches, check_tensors, disk_dtype, is_video_key, parse_dtype, sha256_file)
from planner_service.checkpoint.read import verify_checkpoint
from planner_service.config import PlannerConfig, dtype_name
from planner_service.model.sv_wam import keep_fp32


def save_checkpoint(
    model_or_state_dict: nn.Module | Mapping[str, torch.Tensor],
    cfg: PlannerConfig,
    out_dir: str | os.PathLike,
    branches: Iterable[str] = BRANCHES,
    trained: bool = False,
    shard_bytes: int | None = None,
    *,
    dtype: str | torch.dtype | None = None,
    name: str | None = None,
    version: str = "1",
    training: Mapping[str, Any] | None = None,
) -> CheckpointInfo:
    """Write a checkpoint directory holding `branches` (video-branch tensors are left out without "video").

    `dtype` casts floating tensors (those `keep_fp32` names stay float32) and becomes the config's serving dtype,
    so the checkpoint serves in the dtype it was cast to; `shard_bytes` splits the tensors
    into shards of at most that many bytes (a tensor larger than a shard gets a shard of its own); `training`,
    when given, is stored as config.json's "training" object (how a trained checkpoint was made). The
    tensors are checked against the model that `cfg` and `branches` describe before anything is written,
    and the directory appears atomically: out_dir must not exist yet.
    """
    out_dir = Path(out_dir)
    branches = check_branches(branches, out_dir)
    if out_dir.exists():
        raise CheckpointError("already exists; refusing to overwrite", out_dir)
    dtype = parse_dtype(dtype)
    if dtype is not None and cfg.dtype != dtype_name(dtype):
        cfg = cfg.replace(dtype=dtype_name(dtype))  # cast to bf16, served in bf16 (not upcast back to the config's)
    sd = model_or_state_dict.state_dict() if isinstance(model_or_state_dict, nn.Module) else model_or_state_dict
    tensors: dict[str, torch.Tensor] = {}
    for key, t in sd.items():
        if "video" in branches or not is_video_key(key):
            tensors[key] = t.detach().to("cpu", disk_dtype(key, t.dtype, dtype)).contiguous()
    weights_dtype = dtype_name(dtype) if dtype is not None else _dominant_dtype(tensors)
    entries = {k: TensorEntry("<memory>", tuple(t.shape), t.dtype) for k, t in tensors.items()}
    check_tensors(entries, cfg, branches, weights_dtype, path=out_dir)

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        shards = _plan_shards(tensors, shard_bytes)
        for fname, keys in shards.items():
            save_file({k: tensors[k] for k in keys}, tmp / fname, metadata={"format": "pt"})
            os.chmod(tmp / fname, 0o644)
        if len(shards) > 1:
            index = {
                "metadata": {"total_size": sum(t.nbytes for t in tensors.values())},
                "weight_map": {k: fname for fname, keys in shards.items() for k in keys},
            }
            _write_json(tmp / INDEX_FILE, index)
        config = {
            "format_version": FORMAT_VERSION,
            "name": name or f"sv-wam-{cfg.name}",
            "version": str(version),
            "trained": bool(trained),
            "branches": list(branches),
            "weights_dtype": weights_dtype,
            "planner": cfg.to_dict(),
        }
        if training is not None:
            config["training"] = dict(training)
        _write_json(tmp / CONFIG_FILE, config)
        write_manifest(tmp)
        os.chmod(tmp, 0o755)  # mkdtemp makes it private
        try:
            os.rename(tmp, out_dir)
        except OSError:
            raise CheckpointError("appeared while writing; refusing to overwrite", out_dir) from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return verify_checkpoint(out_dir, verify_hashes=False)


def write_manifest(directory: str | os.PathLike) -> dict[str, Any]:
    """(Re)write manifest.json with the SHA-256 and size of every other file in the directory."""
    directory = Path(directory)
    files = {p.name: {"sha256": sha256_file(p), "size": p.stat().st_size}
             for p in sorted(directory.iterdir()) if p.is_file() and p.name != MANIFEST_FILE}
    manifest = {"format_version": FORMAT_VERSION, "files": files}
    _write_json(directory / MANIFEST_FILE, manifest)
    return manifest


def _write_json(path: Path, obj: Any) -> None:
    # Fixed formatting and key order: the same checkpoint always has the same bytes, hence the same sha256.
    path.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def _plan_shards(tensors: Mapping[str, torch.Tensor], shard_bytes: int | None) -> dict[str, list[str]]:
    """Greedy split in state-dict order; one file when it all fits."""
    total = sum(t.nbytes for t in tensors.values())
    if shard_bytes is None or total <= shard_bytes:
        return {SINGLE_FILE: list(tensors)}
    groups: list[list[str]] = [[]]
    size = 0
    for key, t in tensors.items():
        if groups[-1] and size + t.nbytes > shard_bytes:
            groups.append([])
            size = 0
        groups[-1].append(key)
        size += t.nbytes
    n = len(groups)
    return {f"model-{i + 1:05d}-of-{n:05d}.safetensors": g for i, g in enumerate(groups)}


def _dominant_dtype(tensors: Mapping[str, torch.Tensor]) -> str:
    """The floating dtype of the tensors `keep_fp32` does not pin (most bytes wins); float32 if none."""
    by_bytes: dict[torch.dtype, int] = defaultdict(int)
    for key, t in tensors.items():
        if t.is_floating_point() and not keep_fp32(key):
            by_bytes[t.dtype] += t.nbytes
    return dtype_name(max(by_bytes, key=by_bytes.get)) if by_bytes else "float32"
