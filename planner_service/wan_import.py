"""Import official Wan2.2-TI2V-5B weights (official or diffusers layout) into an SV-WAM checkpoint.

Inputs, as released (reference/wan22.md section 3):
- official DiT: a folder with config.json (the WanModel fields: dim, ffn_dim, num_heads, ...) and
  `diffusion_pytorch_model*.safetensors` (shards + `*.safetensors.index.json`, or one file);
  official VAE: `Wan2.2_VAE.pth`, a pickled plain state dict, read once with `torch.load(weights_only=True)`.
- diffusers: the `transformer/` folder (config.json of WanTransformer3DModel + safetensors) and the `vae/`
  folder (config.json of AutoencoderKLWan + safetensors). Keys are renamed back to the official names with
  the per-key tables in `planner_service/data/wan22_*_official_to_diffusers.json` (one rename function each).
The layout is recognized from the tensor names, not from file names.

The output holds both branches, the backbone tensors unchanged (or cast with `dtype`), seeded fresh `sv.*`
tensors (tokenizers and action head: the SV-WAM additions are not part of the Wan release), the prompt
context given (zero-padded to text_len rows) or zeros, and `trained: false`, because the action path is not.

What it does not know: text encoders (a prompt context is an input file), training, serving.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
import re
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open

from planner_service.checkpoint import BRANCHES, CheckpointError, CheckpointInfo, save_checkpoint
from planner_service.config import ConfigError, DiTConfig, VAEConfig, preset
from planner_service.model.sv_wam import SVWAM, init_weights

log = logging.getLogger(__name__)

DATA = Path(__file__).resolve().parent / "data"
DEFAULT_SHARD_BYTES = 4 << 30
_BLOCK = re.compile(r"^blocks\.(\d+)\.")


@functools.lru_cache(maxsize=None)
def _diffusers_to_official(kind: str) -> dict[str, str]:
    """The inverse of data/wan22_{kind}_official_to_diffusers.json; DiT block keys are kept for block 0 only
    and generalized to any block index by `rename_dit_key`."""
    table = json.loads((DATA / f"wan22_{kind}_official_to_diffusers.json").read_text())
    if kind == "dit":
        table = {k: v for k, v in table.items() if not _BLOCK.match(k) or k.startswith("blocks.0.")}
    return {v: k for k, v in table.items()}


def rename_dit_key(key: str) -> str:
    """A diffusers WanTransformer3DModel key -> the official WanModel key."""
    m = _BLOCK.match(key)
    probe = _BLOCK.sub("blocks.0.", key) if m else key
    official = _diffusers_to_official("dit").get(probe)
    if official is None:
        raise KeyError(key)
    return _BLOCK.sub(f"blocks.{m.group(1)}.", official) if m else official


def rename_vae_key(key: str) -> str:
    """A diffusers AutoencoderKLWan key -> the official WanVAE_ key."""
    return _diffusers_to_official("vae")[key]


def _rename(tensors: dict[str, torch.Tensor], rename, source: Path) -> dict[str, torch.Tensor]:
    out = {}
    for key, t in tensors.items():
        try:
            out[rename(key)] = t
        except KeyError:
            raise CheckpointError("diffusers key with no official name in the mapping table", source,
                                  key=key) from None
    return out


# -- reading the release files -------------------------------------------------------------------------------

def read_safetensors_folder(folder: Path) -> dict[str, torch.Tensor]:
    """All tensors of a folder's safetensors (an index json's shards, or its one file), memory-mapped."""
    indexes = sorted(folder.glob("*.safetensors.index.json"))
    if len(indexes) > 1:
        raise CheckpointError(f"more than one index: {[p.name for p in indexes]}", folder)
    if indexes:
        try:
            files = sorted(set(json.loads(indexes[0].read_text())["weight_map"].values()))
        except (json.JSONDecodeError, KeyError, TypeError):
            raise CheckpointError("not a valid index (expected weight_map)", folder, indexes[0].name) from None
    else:
        files = [p.name for p in sorted(folder.glob("*.safetensors"))]
        if len(files) != 1:
            raise CheckpointError(f"expected one .safetensors file or an index json, found {files}", folder)
    tensors: dict[str, torch.Tensor] = {}
    for name in files:
        tensors.update(_read_safetensors(folder / name))
    return tensors


def _read_safetensors(file: Path) -> dict[str, torch.Tensor]:
    if not file.is_file():
        raise CheckpointError("missing", file.parent, file.name)
    try:
        with safe_open(file, framework="pt", device="cpu") as f:  # zero-copy views of the mapped file
            return {k: f.get_tensor(k) for k in f.keys()}
    except SafetensorError as e:
        raise CheckpointError(f"corrupt or truncated safetensors file ({e})", file.parent, file.name) from None


def _read_json(file: Path) -> dict[str, Any]:
    try:
        return json.loads(file.read_text())
    except FileNotFoundError:
        raise CheckpointError("missing", file.parent, file.name) from None
    except json.JSONDecodeError as e:
        raise CheckpointError(f"not valid JSON ({e})", file.parent, file.name) from None


def read_dit(folder: str | os.PathLike, base: DiTConfig) -> tuple[dict[str, torch.Tensor], DiTConfig, str]:
    """(official-named DiT tensors, the DiT config, "official" | "diffusers") from a release folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointError("--dit must be a folder (config.json + safetensors)", folder)
    raw = _read_json(folder / "config.json")
    tensors = read_safetensors_folder(folder)
    if "condition_embedder.time_proj.weight" in tensors:
        heads, head_dim = raw.get("num_attention_heads"), raw.get("attention_head_dim")
        fields = {
            "num_heads": heads, "dim": heads * head_dim if heads and head_dim else None,
            "ffn_dim": raw.get("ffn_dim"), "num_layers": raw.get("num_layers"), "freq_dim": raw.get("freq_dim"),
            "in_dim": raw.get("in_channels"), "out_dim": raw.get("out_channels"), "text_dim": raw.get("text_dim"),
            "eps": raw.get("eps"), "rope_max_positions": raw.get("rope_max_seq_len"),
            "patch_size": tuple(raw["patch_size"]) if "patch_size" in raw else None,
        }
        layout, tensors = "diffusers", _rename(tensors, rename_dit_key, folder)
    else:
        # The official class never reads patch_size / text_dim from config.json; those stay the base's.
        names = ("dim", "ffn_dim", "freq_dim", "in_dim", "out_dim", "num_heads", "num_layers", "text_len", "eps")
        fields = {k: raw.get(k) for k in names}
        layout = "official"
    try:
        cfg = dataclasses.replace(base, **{k: v for k, v in fields.items() if v is not None})
    except (ConfigError, TypeError) as e:
        raise CheckpointError(f"DiT config does not describe a valid model ({e})", folder, "config.json") from None
    return tensors, cfg, layout


def read_vae(path: str | os.PathLike, base: VAEConfig) -> tuple[dict[str, torch.Tensor], VAEConfig, str]:
    """(official-named VAE tensors, the VAE config, layout) from Wan2.2_VAE.pth, a .safetensors file, or a
    diffusers vae/ folder."""
    path = Path(path)
    cfg = base
    if path.is_dir():
        tensors = read_safetensors_folder(path)
        raw = _read_json(path / "config.json") if (path / "config.json").exists() else {}
        fields = {"dim": raw.get("base_dim"), "dec_dim": raw.get("decoder_base_dim"), "z_dim": raw.get("z_dim"),
                  "dim_mult": raw.get("dim_mult"), "num_res_blocks": raw.get("num_res_blocks"),
                  "temporal_downsample": raw.get("temperal_downsample"),
                  "latents_mean": raw.get("latents_mean"), "latents_std": raw.get("latents_std")}
        fields = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items() if v is not None}
        try:
            cfg = dataclasses.replace(base, **fields)
        except (ConfigError, TypeError) as e:
            raise CheckpointError(f"VAE config does not describe a valid model ({e})", path, "config.json") from None
    elif path.suffix == ".safetensors":
        tensors = _read_safetensors(path)
    elif path.is_file():
        tensors = _torch_load_state_dict(path)
    else:
        raise CheckpointError("--vae must be Wan2.2_VAE.pth, a .safetensors file or a diffusers vae/ folder", path)
    if "quant_conv.weight" in tensors or "encoder.conv_in.weight" in tensors:
        return _rename(tensors, rename_vae_key, path), cfg, "diffusers"
    return tensors, cfg, "official"


def _torch_load_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """A pickled plain state dict, read with weights_only=True (no code runs) and memory-mapped."""
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:  # torch raises several types for a bad or unsafe pickle
        raise CheckpointError(f"not a loadable weights-only torch file ({type(e).__name__}: {e})",
                              path.parent, path.name) from None
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise CheckpointError("expected a plain state dict {name: tensor}", path.parent, path.name)
    return dict(sd)


def read_prompt_context(path: str | os.PathLike, text_len: int, text_dim: int) -> torch.Tensor:
    """A text-encoder output [L <= text_len, text_dim] (or [1, L, text_dim]) from a .safetensors file holding
    one tensor (or "prompt_context"), or a weights-only torch file; zero-padded to [text_len, text_dim]."""
    path = Path(path)
    if path.suffix == ".safetensors":
        tensors = _read_safetensors(path)
    else:
        obj = torch.load(path, map_location="cpu", weights_only=True)
        tensors = {"prompt_context": obj} if isinstance(obj, torch.Tensor) else obj
    if not isinstance(tensors, dict):
        raise CheckpointError("expected a tensor or {name: tensor}", path.parent, path.name)
    ctx = tensors.get("prompt_context")
    if ctx is None:
        if len(tensors) != 1:
            raise CheckpointError(f"holds {sorted(tensors)}; expected one tensor or 'prompt_context'",
                                  path.parent, path.name)
        ctx = next(iter(tensors.values()))
    if ctx.ndim == 3 and ctx.shape[0] == 1:
        ctx = ctx[0]
    if ctx.ndim != 2 or ctx.shape[1] != text_dim or ctx.shape[0] > text_len:
        raise CheckpointError(f"prompt context has shape {list(ctx.shape)}; expected [L <= {text_len}, {text_dim}]",
                              path.parent, path.name)
    out = torch.zeros(text_len, text_dim, dtype=torch.float32)
    out[: ctx.shape[0]] = ctx.float()
    return out


# -- the import ----------------------------------------------------------------------------------------------

def import_wan(
    dit: str | os.PathLike,
    vae: str | os.PathLike,
    out: str | os.PathLike,
    prompt_context: str | os.PathLike | None = None,
    preset_name: str = "wan2.2-ti2v-5b",
    seed: int = 0,
    dtype: str | torch.dtype | None = None,
    shard_bytes: int | None = DEFAULT_SHARD_BYTES,
) -> CheckpointInfo:
    """Write an SV-WAM checkpoint (both branches, trained: false) from official Wan2.2 weights.

    The planner config is `preset_name`'s, with the DiT (and, for diffusers, the VAE) fields that the release's
    config.json carries; every tensor is checked against the model that config describes before writing.
    """
    base = preset(preset_name)
    dit_sd, dit_cfg, dit_layout = read_dit(dit, base.dit)
    vae_sd, vae_cfg, vae_layout = read_vae(vae, base.vae)
    try:
        cfg = base.replace(dit=dit_cfg, vae=vae_cfg)
    except ConfigError as e:
        raise CheckpointError(f"the release's DiT/VAE configs do not fit preset {preset_name!r} ({e})", out) from None
    with torch.device("meta"):
        model = SVWAM(cfg, branches=BRANCHES)
    sv = init_weights(model.sv, seed)  # fresh, seeded: the SV-WAM additions are not in the release
    if prompt_context is not None:
        sv.prompt_context.copy_(read_prompt_context(prompt_context, cfg.dit.text_len, cfg.dit.text_dim))
    else:
        sv.prompt_context.zero_()
    tensors = {f"dit.{k}": v for k, v in dit_sd.items()}
    tensors.update({f"vae.{k}": v for k, v in vae_sd.items()})
    tensors.update({f"sv.{k}": v for k, v in sv.state_dict().items()})
    log.info("importing Wan2.2 DiT (%s layout, %s) and VAE (%s layout, %s) into %s",
             dit_layout, dit, vae_layout, vae, out)
    try:
        return save_checkpoint(tensors, cfg, out, BRANCHES, trained=False, shard_bytes=shard_bytes, dtype=dtype,
                               name=f"sv-wam-{cfg.name}-import", version="1")
    except CheckpointError as e:  # name the release file set the bad tensor came from
        key = e.key or ""
        if key.startswith(("dit.", "vae.")):
            source, name = (dit, key[4:]) if key.startswith("dit.") else (vae, key[4:])
            raise CheckpointError(e.message.replace("config.json implies", "the config implies"), source,
                                  key=name) from None
        raise
