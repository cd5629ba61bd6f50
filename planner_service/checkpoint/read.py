"""Reading and verifying a checkpoint without loading it: config.json, manifest.json, the safetensors headers.

Verification checks every listed file's size (and SHA-256), that nothing unlisted is present, config.json's fields,
and every tensor's key, shape and dtype from the headers against a model of the config built on the meta device;
each refusal is a `CheckpointError` naming the file and the key. Only safetensors are read: serving never unpickles.

What it does not know: tensor data (`load` reads it; `verify_checkpoint(check_finite=True)` only scans it), models
on a real device, writing.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Mapping

import torch
from safetensors import SafetensorError, safe_open

from planner_service.checkpoint.format import (
    CONFIG_FILE, FORMAT_VERSION, INDEX_FILE, MANIFEST_FILE, SINGLE_FILE, ST_DTYPES, CheckpointError, CheckpointInfo,
    TensorEntry, check_branches, check_tensors, expected_tensors, sha256_file)
from planner_service.config import DTYPE_NAMES, PlannerConfig, dtype_name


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
    branches = check_branches(raw["branches"], path)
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
                if st_dtype not in ST_DTYPES:
                    raise CheckpointError(f"unsupported dtype {st_dtype}", path, fname, key)
                out.append((key, tuple(s.get_shape()), ST_DTYPES[st_dtype]))
            return out
    except SafetensorError as e:
        raise CheckpointError(f"corrupt or truncated safetensors file ({e})", path, fname) from None


def verify_checkpoint(path: str | os.PathLike, verify_hashes: bool = True,
                      check_finite: bool = False) -> CheckpointInfo:
    """Verify manifest, config and every tensor header against the model the config describes; no tensor is
    loaded unless `check_finite`, which reads each tensor once to refuse NaN/Inf."""
    info, layout = open_checkpoint(Path(path), verify_hashes)
    if check_finite:
        _check_finite(info.path, layout, layout.keys())
    return info


def open_checkpoint(path: Path, verify_hashes: bool) -> tuple[CheckpointInfo, dict[str, TensorEntry]]:
    """The verified checkpoint's info and its tensor layout (key -> entry), as the loader and strip read them."""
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
