"""The checkpoint format: file names, the error type, what a tensor entry and a verified checkpoint hold, which
dtype each tensor takes on disk, and the tensors a config and its branches imply.

A checkpoint is a directory (docs/design.md#checkpoint-format):
    config.json                      {"format_version", "name", "version", "trained", "branches",
                                      "weights_dtype", "planner": PlannerConfig.to_dict()}
    model.safetensors                or shards model-0000N-of-0000M.safetensors + model.safetensors.index.json
                                     ({"metadata": {"total_size"}, "weight_map": {key: shard}})
    manifest.json                    {"format_version", "files": {name: {"sha256", "size"}}} for every other file
Keys are `dit.<official Wan DiT key>`, `vae.<official Wan VAE key>`, `sv.<SV-WAM addition>`. The video branch
is `dit.head.*`, `vae.decoder.*`, `vae.conv2.*`; a deploy checkpoint (branches ["action"]) holds none of it.
The checkpoint's identity (`sha256`) is the SHA-256 of manifest.json, which pins every byte of every file.

`weights_dtype` is the dtype of the floating tensors on disk, except that tensors `keep_fp32` names (time
embedding, modulations, norms, heads, sv.*) may be float32 in a bf16/fp16 checkpoint.

What it does not know: reading or writing files (`read`, `load`, `write`), images, the sampler, the service.
"""

from __future__ import annotations

import functools
import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import torch

from planner_service.config import PlannerConfig, dtype_name, torch_dtype
from planner_service.model.sv_wam import SVWAM, VIDEO_BRANCH_PREFIXES, keep_fp32

FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
MANIFEST_FILE = "manifest.json"
SINGLE_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"
BRANCHES = ("action", "video")

ST_DTYPES = {  # safetensors header dtype -> torch dtype
    "F64": torch.float64, "F32": torch.float32, "BF16": torch.bfloat16, "F16": torch.float16,
    "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8,
    "BOOL": torch.bool,
}


class CheckpointError(Exception):
    """A checkpoint that can not be used as it is; names the checkpoint, the file and the key where known."""

    def __init__(self, message: str, path: str | os.PathLike | None = None, file: str | None = None,
                 key: str | None = None):
        self.message, self.path, self.file, self.key = message, path, file, key
        where = " ".join(p for p in (
            f"checkpoint {path}:" if path is not None else "",
            f"{file}:" if file else "",
            f"key {key!r}:" if key else "",
        ) if p)
        super().__init__(f"{where} {message}" if where else message)


@dataclass(frozen=True)
class TensorEntry:
    """Where one tensor lives and what its header says."""

    file: str
    shape: tuple[int, ...]
    dtype: torch.dtype

    @property
    def numel(self) -> int:
        n = 1
        for s in self.shape:
            n *= s
        return n

    @property
    def nbytes(self) -> int:
        return self.numel * self.dtype.itemsize


@dataclass
class CheckpointInfo:
    """What a verified checkpoint holds. `branches` are the ones on disk; `parameters`/`bytes` count all of them."""

    path: Path
    name: str
    version: str
    sha256: str
    trained: bool
    branches: tuple[str, ...]
    config: PlannerConfig
    weights_dtype: str
    tensors: int
    parameters: int
    bytes: int
    dtypes: dict[str, int]
    files: dict[str, dict[str, Any]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path), "name": self.name, "version": self.version, "sha256": self.sha256,
            "trained": self.trained, "branches": list(self.branches), "dtype": self.weights_dtype,
            "dtypes": self.dtypes, "tensors": self.tensors, "parameters": self.parameters, "bytes": self.bytes,
            "files": self.files, "config": self.config.to_dict(),
        }


def parse_dtype(dtype: str | torch.dtype | None) -> torch.dtype | None:
    """torch dtype of a name of either spelling (config.dtype_name); None stays None; ConfigError if unknown."""
    return None if dtype is None else torch_dtype(dtype)


def is_video_key(key: str) -> bool:
    return key.startswith(VIDEO_BRANCH_PREFIXES)


def disk_dtype(key: str, tensor_dtype: torch.dtype, dtype: torch.dtype | None) -> torch.dtype:
    """The dtype a tensor takes when a model or checkpoint is cast to `dtype` (None: unchanged)."""
    if dtype is None or not tensor_dtype.is_floating_point:
        return tensor_dtype
    return torch.float32 if keep_fp32(key) else dtype


def check_branches(branches: Iterable[str], path) -> tuple[str, ...]:
    """`branches` in BRANCHES order; CheckpointError unless it is ["action"] or ["action", "video"]."""
    branches = tuple(branches)
    if "action" not in branches or not set(branches) <= set(BRANCHES) or len(set(branches)) != len(branches):
        raise CheckpointError(f"branches must be ['action'] or ['action', 'video'], got {list(branches)}", path)
    return tuple(b for b in BRANCHES if b in branches)


def sha256_file(path: Path, chunk: int = 8 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


@functools.lru_cache(maxsize=8)
def expected_tensors(cfg: PlannerConfig, branches: tuple[str, ...]) -> tuple[dict[str, TensorEntry], frozenset[str]]:
    """The state dict the model of `cfg` with `branches` has (built on meta), and which keys are parameters."""
    with torch.device("meta"):
        model = SVWAM(cfg, branches=branches)
    expected = {k: TensorEntry("<model>", tuple(t.shape), t.dtype) for k, t in model.state_dict().items()}
    return expected, frozenset(k for k, _ in model.named_parameters())


def check_tensors(layout: Mapping[str, TensorEntry], cfg: PlannerConfig, branches: Iterable[str],
                  weights_dtype: str, path=None) -> None:
    """The tensors are exactly the model's: same keys, the shapes config.json implies, the declared dtype."""
    branches = tuple(branches)
    expected, _ = expected_tensors(cfg, branches)
    missing = sorted(expected.keys() - layout.keys())
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise CheckpointError(f"missing tensor{more}; the config and branches {list(branches)} need it",
                              path, None, missing[0])
    for key in layout.keys() - expected.keys():
        raise CheckpointError(f"unexpected tensor: not part of the model for branches {list(branches)}",
                              path, layout[key].file, key)
    wdt = torch_dtype(weights_dtype)
    for key, want in expected.items():
        got = layout[key]
        if got.shape != want.shape:
            raise CheckpointError(f"shape {list(got.shape)}, but config.json implies {list(want.shape)}",
                                  path, got.file, key)
        if want.dtype.is_floating_point:
            allowed = {wdt, torch.float32} if keep_fp32(key) else {wdt}
            if got.dtype not in allowed:
                raise CheckpointError(f"dtype {dtype_name(got.dtype)}, but the checkpoint's weights_dtype is "
                                      f"{weights_dtype}", path, got.file, key)
        elif got.dtype != want.dtype:
            raise CheckpointError(f"dtype {dtype_name(got.dtype)}, the model needs {dtype_name(want.dtype)}",
                                  path, got.file, key)
