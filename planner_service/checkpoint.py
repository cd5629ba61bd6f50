"""SV-WAM checkpoints: the directory format, a verifying memory-mapped loader, the video-branch strip, the demo.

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

Loading builds the model on the meta device, reads each wanted tensor straight from the safetensors file
(memory-mapped, zero-copy when dtype and device already match; one tensor at a time otherwise, so two full
copies never coexist) and assigns it with `load_state_dict(strict=True, assign=True)`. Video-branch tensors
are never read when only the action branch is loaded. Only safetensors are read: serving never unpickles.

What it does not know: images, the sampler, the service. Official Wan2.2 weights come in through
`planner_service.wan_import`.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import shutil
import tempfile
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch import nn

from planner_service.config import DTYPE_NAMES, PlannerConfig, torch_dtype
from planner_service.config import preset as preset_config
from planner_service.model.sv_wam import (
    SVWAM, VIDEO_BRANCH_PREFIXES, cast_for_inference, held_key, init_weights, keep_fp32)

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
MANIFEST_FILE = "manifest.json"
SINGLE_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"
BRANCHES = ("action", "video")
DEFAULT_DEMO_SEED = 0
WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"

_ST_DTYPES = {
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


def dtype_name(dtype: torch.dtype) -> str:
    """torch's name of any dtype ("bfloat16", "int64"), for messages and config.json."""
    return str(dtype).removeprefix("torch.")


def is_video_key(key: str) -> bool:
    return key.startswith(VIDEO_BRANCH_PREFIXES)


def disk_dtype(key: str, tensor_dtype: torch.dtype, dtype: torch.dtype | None) -> torch.dtype:
    """The dtype a tensor takes when a model or checkpoint is cast to `dtype` (None: unchanged)."""
    if dtype is None or not tensor_dtype.is_floating_point:
        return tensor_dtype
    return torch.float32 if keep_fp32(key) else dtype


# -- writing -------------------------------------------------------------------------------------------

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
    branches = _check_branches(branches, out_dir)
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


def sha256_file(path: Path, chunk: int = 8 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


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


def _check_branches(branches: Iterable[str], path) -> tuple[str, ...]:
    branches = tuple(branches)
    if "action" not in branches or not set(branches) <= set(BRANCHES) or len(set(branches)) != len(branches):
        raise CheckpointError(f"branches must be ['action'] or ['action', 'video'], got {list(branches)}", path)
    return tuple(b for b in BRANCHES if b in branches)


# -- reading and verification ------------------------------------------------------------------------------

def read_config(path: str | os.PathLike) -> dict[str, Any]:
    """config.json parsed and checked; "planner" is returned as a PlannerConfig."""
    path = Path(path)
    try:
        raw = json.loads((path / CONFIG_FILE).read_text())
    except FileNotFoundError:
        raise CheckpointError("missing", path, CONFIG_FILE) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"not valid JSON ({e})", path, CONFIG_FILE) from None
    if not isinstance(raw, dict):
        raise CheckpointError("must hold a JSON object", path, CONFIG_FILE)
    if raw.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"format_version {raw.get('format_version')!r}, this loader reads {FORMAT_VERSION}",
                              path, CONFIG_FILE)
    required = ("name", "version", "trained", "branches", "weights_dtype", "planner")
    missing = [k for k in required if k not in raw]
    if missing:
        raise CheckpointError(f"missing fields {missing}", path, CONFIG_FILE)
    try:
        cfg = PlannerConfig.from_dict(raw["planner"])
    except (TypeError, ValueError, KeyError, AttributeError) as e:  # ConfigError is a ValueError
        raise CheckpointError(f"invalid planner config ({type(e).__name__}: {e})", path, CONFIG_FILE) from None
    if raw["weights_dtype"] not in DTYPE_NAMES:
        raise CheckpointError(f"unknown weights_dtype {raw['weights_dtype']!r}", path, CONFIG_FILE)
    if not isinstance(raw["trained"], bool):
        raise CheckpointError("'trained' must be true or false", path, CONFIG_FILE)
    branches = _check_branches(raw["branches"], path)
    return {**raw, "planner": cfg, "branches": branches}


def check_manifest(path: str | os.PathLike, verify_hashes: bool = True) -> dict[str, Any]:
    """Every file listed with its size (and hash), and nothing unlisted."""
    path = Path(path)
    try:
        manifest = json.loads((path / MANIFEST_FILE).read_text())
        files = manifest["files"]
        if not isinstance(files, dict):
            raise TypeError("files is not an object")
    except FileNotFoundError:
        raise CheckpointError("missing", path, MANIFEST_FILE) from None
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
        raise CheckpointError("not a valid manifest (expected {'files': {name: {sha256, size}}})",
                              path, MANIFEST_FILE) from None
    present = {p.name for p in path.iterdir() if p.is_file() and p.name != MANIFEST_FILE}
    unlisted = sorted(present - set(files))
    if unlisted:
        raise CheckpointError("file is not listed in manifest.json", path, unlisted[0])
    for name, entry in sorted(files.items()):
        file = path / name
        if name not in present:
            raise CheckpointError("listed in manifest.json but missing", path, name)
        size = file.stat().st_size
        if size != entry.get("size"):
            raise CheckpointError(f"size {size} bytes, manifest.json says {entry.get('size')} "
                                  "(truncated or replaced file)", path, name)
        if verify_hashes:
            digest = sha256_file(file)
            if digest != entry.get("sha256"):
                raise CheckpointError(f"sha256 {digest} does not match manifest.json ({entry.get('sha256')})",
                                      path, name)
    return manifest


def read_layout(path: str | os.PathLike) -> dict[str, TensorEntry]:
    """Key -> (file, shape, dtype) for every tensor, from the safetensors headers (no tensor data is read)."""
    path = Path(path)
    has_single, has_index = (path / SINGLE_FILE).exists(), (path / INDEX_FILE).exists()
    if has_single == has_index:
        raise CheckpointError(f"must hold exactly one of {SINGLE_FILE} or {INDEX_FILE}", path)
    weight_map = None
    if has_index:
        try:
            index = json.loads((path / INDEX_FILE).read_text())
            weight_map, total_size = index["weight_map"], index["metadata"]["total_size"]
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
            raise CheckpointError("not a valid index (expected weight_map and metadata.total_size)",
                                  path, INDEX_FILE) from None
        files = sorted(set(weight_map.values()))
    else:
        files = [SINGLE_FILE]
    layout: dict[str, TensorEntry] = {}
    for fname in files:
        if not (path / fname).is_file():
            raise CheckpointError(f"named by {INDEX_FILE} but missing", path, fname)
        for key, shape, dtype in _header(path, fname):
            if key in layout:
                raise CheckpointError(f"also stored in {layout[key].file}", path, fname, key)
            layout[key] = TensorEntry(fname, shape, dtype)
    if weight_map is not None:
        for key, fname in weight_map.items():
            if key not in layout:
                raise CheckpointError(f"{INDEX_FILE} maps it to {fname}, which does not hold it", path, fname, key)
            if layout[key].file != fname:
                raise CheckpointError(f"{INDEX_FILE} maps it to {fname}, but it is stored in {layout[key].file}",
                                      path, layout[key].file, key)
        for key in layout.keys() - weight_map.keys():
            raise CheckpointError(f"not listed in {INDEX_FILE}", path, layout[key].file, key)
        actual = sum(e.nbytes for e in layout.values())
        if total_size != actual:
            raise CheckpointError(f"metadata.total_size {total_size} but the tensors hold {actual} bytes",
                                  path, INDEX_FILE)
    return layout


def _header(path: Path, fname: str) -> list[tuple[str, tuple[int, ...], torch.dtype]]:
    try:
        with safe_open(path / fname, framework="pt", device="cpu") as f:
            out = []
            for key in f.keys():
                s = f.get_slice(key)
                st_dtype = s.get_dtype()
                if st_dtype not in _ST_DTYPES:
                    raise CheckpointError(f"unsupported dtype {st_dtype}", path, fname, key)
                out.append((key, tuple(s.get_shape()), _ST_DTYPES[st_dtype]))
            return out
    except SafetensorError as e:
        raise CheckpointError(f"corrupt or truncated safetensors file ({e})", path, fname) from None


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


def verify_checkpoint(path: str | os.PathLike, verify_hashes: bool = True,
                      check_finite: bool = False) -> CheckpointInfo:
    """Verify manifest, config and every tensor header against the model the config describes; no tensor is
    loaded unless `check_finite`, which reads each tensor once to refuse NaN/Inf."""
    info, layout = _open(Path(path), verify_hashes)
    if check_finite:
        _check_finite(info.path, layout, layout.keys())
    return info


def _open(path: Path, verify_hashes: bool) -> tuple[CheckpointInfo, dict[str, TensorEntry]]:
    if not path.is_dir():
        raise CheckpointError("not a directory", path)
    manifest = check_manifest(path, verify_hashes)
    config = read_config(path)
    layout = read_layout(path)
    cfg, branches = config["planner"], config["branches"]
    check_tensors(layout, cfg, branches, config["weights_dtype"], path)
    _, params = expected_tensors(cfg, branches)
    dtypes: dict[str, int] = defaultdict(int)
    for e in layout.values():
        dtypes[dtype_name(e.dtype)] += 1
    info = CheckpointInfo(
        path=path, name=str(config["name"]), version=str(config["version"]),
        sha256=hashlib.sha256((path / MANIFEST_FILE).read_bytes()).hexdigest(),
        trained=config["trained"], branches=branches, config=cfg, weights_dtype=config["weights_dtype"],
        tensors=len(layout), parameters=sum(e.numel for k, e in layout.items() if k in params),
        bytes=sum(e.nbytes for e in layout.values()), dtypes=dict(sorted(dtypes.items())),
        files=manifest["files"],
    )
    return info, layout


def _check_finite(path: Path, layout: Mapping[str, TensorEntry], keys: Iterable[str]) -> None:
    by_file = defaultdict(list)
    for k in keys:
        by_file[layout[k].file].append(k)
    for fname, file_keys in sorted(by_file.items()):
        with safe_open(path / fname, framework="pt", device="cpu") as f:
            for k in file_keys:
                t = f.get_tensor(k)
                if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                    raise CheckpointError("holds NaN or Inf values", path, fname, k)


# -- loading -------------------------------------------------------------------------------------------------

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
    info, layout = _open(path, verify)
    return _read_tensors(info, layout, branches, device, dtype, check_finite), info


def _read_tensors(info: CheckpointInfo, layout: Mapping[str, TensorEntry], branches: Iterable[str],
                  device: str | torch.device, dtype: str | torch.dtype | None,
                  check_finite: bool, keep: Callable[[str], bool] = lambda key: False) -> dict[str, torch.Tensor]:
    """The wanted tensors, cast to `dtype` (`disk_dtype`) except those `keep` names, read as stored."""
    path = info.path
    branches = _check_branches(branches, path)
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
    (`WanDiT.hold_bf16`: bitwise the same outputs, half their float32 memory, never widened whole), where it
    applies; else they are widened as the rest.
    """
    path = Path(path)
    branches = _check_branches(branches, path)
    info, layout = _open(path, verify)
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
        if (held := model.dit.hold_bf16()):
            log.info("block weights held in bf16 for float32 compute (%.0f MB)", held / 2**20)
        else:
            cast_for_inference(model, dtype)  # where holding does not apply (no kernels): float32 throughout
    if prepare:
        model.prepare()
    log.info("loaded checkpoint %s (%s, sha256 %s, branches %s, %s on %s)", path, info.name, info.sha256[:12],
             list(branches), dtype_name(dtype), device)
    return model, info


# -- strip ---------------------------------------------------------------------------------------------------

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
    info, layout = _open(src, verify_hashes=True)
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


# -- the demo checkpoint and the embedded default ------------------------------------------------------------

def make_demo_checkpoint(out: str | os.PathLike, preset: str = "demo", seed: int = 0,
                         shard_bytes: int | None = None, dtype: str | torch.dtype | None = None,
                         prompt_tokens: int | None = None) -> CheckpointInfo:
    """A seeded random checkpoint of a preset holding both branches; honestly `trained: false`.
    The same arguments always give the same bytes, hence the same sha256. prompt_tokens: the prompt's first rows
    kept and the rest zero, as Wan pads a prompt to text_len (an imported checkpoint's form: its padding attends
    as one key, `dit.distinct_rows`); by default every row is drawn, the most keys a cross-attention reads."""
    cfg = preset_config(preset)
    text_len = cfg.dit.text_len
    if prompt_tokens is not None and not 1 <= prompt_tokens <= text_len:
        raise CheckpointError(f"prompt_tokens {prompt_tokens}: the prompt has 1 to {text_len} tokens (text_len)")
    with torch.device("meta"):
        model = SVWAM(cfg, branches=BRANCHES)
    init_weights(model, seed)
    name = f"sv-wam-{preset}-random-seed{seed}"
    if prompt_tokens is not None and prompt_tokens < text_len:
        model.pad_prompt(prompt_tokens)
        name += f"-prompt{prompt_tokens}"
    return save_checkpoint(model, cfg, out, BRANCHES, trained=False, shard_bytes=shard_bytes, dtype=dtype,
                           name=name, version="1")


def default_checkpoint_dir(root: str | os.PathLike | None = None) -> Path:
    """The embedded default checkpoint, `weights/demo`: the demo preset trained in the demo world
    (`planner-service train-demo`, then strip to bf16), committed with its manifest and loaded verified like any
    other, `trained: true`.

    Where `root/demo` holds no checkpoint (an empty `root`, as in tests, or a checkout without the weights), the
    demo preset with seeded random weights (seed `DEFAULT_DEMO_SEED`, `trained: false`) is made there on first
    use (a few seconds) into a temp directory and renamed into place, so a half-written checkpoint is never seen
    and concurrent first uses agree. `make_demo_checkpoint` / `planner-service make-demo` make that random one
    anywhere."""
    root = Path(root) if root is not None else WEIGHTS_DIR
    path = root / "demo"
    if not (path / MANIFEST_FILE).exists():
        log.info("no checkpoint at %s: creating the untrained (random, seed %d) demo checkpoint there", path,
                 DEFAULT_DEMO_SEED)
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".demo.build-", dir=root))
        try:
            make_demo_checkpoint(tmp / "demo", "demo", seed=DEFAULT_DEMO_SEED)
            try:
                os.rename(tmp / "demo", path)
            except OSError:
                if not (path / MANIFEST_FILE).exists():
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return path
