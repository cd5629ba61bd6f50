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

from planner_service.checkpoint.format import BRANCHES, CheckpointError, CheckpointInfo
from planner_service.checkpoint.write import save_checkpoint
from planner_service.config import ConfigError, DiTConfig, VAEConfig, preset
from planner_service.model.sv_wam import SVWAM, init_weights

log = logging.getLogger(__name__)

DATA = Path(__file__).resolve().parents[1] / "data"  # package data: planner_service/data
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


# The table is the 5B VAE's (num_res_blocks 2): an encoder stage holds resnets 0..1 then its downsampler at
# index 2 of `downsamples`, a decoder stage resnets 0..2 then its upsampler at index 3 of `upsamples`. Any other
# num_res_blocks moves those indices; a block key is looked up at the table's index and moved back.
_VAE_STAGE = re.compile(r"^(encoder\.down_blocks|decoder\.up_blocks)\.(\d+)\.(resnets\.(\d+)|downsampler|upsampler)\.")
_TABLE_RES_BLOCKS = 2


def rename_vae_key(key: str, num_res_blocks: int = _TABLE_RES_BLOCKS) -> str:
    """A diffusers AutoencoderKLWan key -> the official WanVAE_ key, for a VAE of `num_res_blocks` per stage."""
    m = _VAE_STAGE.match(key)
    if m is None:
        return _diffusers_to_official("vae")[key]
    decoder = m.group(1).startswith("decoder")
    resnets = num_res_blocks + decoder  # a decoder stage has one more residual block
    if m.group(4) is not None:
        j = int(m.group(4))
        if j >= resnets:
            raise KeyError(key)
        probe, index = f"resnets.{min(j, 1)}", j  # resnets 1.. share a layout (only resnet 0 has a shortcut)
    else:
        probe, index = m.group(3), resnets  # the sampler follows the stage's residual blocks
    official = _diffusers_to_official("vae")[key[:m.start(3)] + probe + key[m.end(3):]]
    parts = official.split(".")  # encoder.downsamples.{i}.downsamples.{index}.rest
    parts[4] = str(index)
    return ".".join(parts)


def vae_res_blocks(tensors, layout: str) -> int | None:
    """num_res_blocks as the VAE's tensor names say (residual blocks of the first encoder stage)."""
    pattern = (re.compile(r"^encoder\.down_blocks\.0\.resnets\.(\d+)\.") if layout == "diffusers"
               else re.compile(r"^encoder\.downsamples\.0\.downsamples\.(\d+)\.residual\."))
    found = {int(m.group(1)) for k in tensors if (m := pattern.match(k))}
    return len(found) or None


def _rename(tensors: dict[str, torch.Tensor], rename, source: Path, layout: str = "") -> dict[str, torch.Tensor]:
    out = {}
    for key, t in tensors.items():
        try:
            out[rename(key)] = t
        except KeyError:
            where = f" of a VAE with {layout}" if layout else ""
            raise CheckpointError(f"diffusers key with no official name{where} in the mapping table", source,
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
    layout = "diffusers" if "quant_conv.weight" in tensors or "encoder.conv_in.weight" in tensors else "official"
    cfg = _with_res_blocks(cfg, vae_res_blocks(tensors, layout), path)
    if layout == "diffusers":
        rename = functools.partial(rename_vae_key, num_res_blocks=cfg.num_res_blocks)
        return _rename(tensors, rename, path, f"num_res_blocks {cfg.num_res_blocks}"), cfg, layout
    return tensors, cfg, layout


def _with_res_blocks(cfg: VAEConfig, found: int | None, path: Path) -> VAEConfig:
    """The VAE config with the num_res_blocks its tensors have (a config.json that says otherwise is refused)."""
    if found is None or found == cfg.num_res_blocks:
        return cfg
    if path.is_dir() and (path / "config.json").exists():
        raise CheckpointError(f"config.json says num_res_blocks {cfg.num_res_blocks}, the tensors hold {found} "
                              "residual blocks per stage", path, "config.json")
    log.info("VAE %s: num_res_blocks %d (from its tensors; the preset says %d)", path, found, cfg.num_res_blocks)
    try:
        return dataclasses.replace(cfg, num_res_blocks=found)
    except (ConfigError, TypeError) as e:
        raise CheckpointError(f"unsupported VAE layout: num_res_blocks {found} ({e})", path) from None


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


# -- recognizing a release -----------------------------------------------------------------------------------

_RELEASE_CLASSES = {"WanModel": "official DiT", "WanTransformer3DModel": "diffusers DiT",
                    "AutoencoderKLWan": "diffusers VAE"}


def release_kind(path: str | os.PathLike) -> str | None:
    """What Wan2.2 release folder `path` is ("official", "diffusers DiT", ...), or None for anything else; from the
    file names and config.json's `_class_name`, without reading a tensor."""
    path = Path(path)
    if not path.is_dir() or (path / "manifest.json").exists():
        return None
    if (path / "model_index.json").exists() or ((path / "transformer").is_dir() and (path / "vae").is_dir()):
        return "diffusers pipeline"
    try:
        cls = json.loads((path / "config.json").read_text()).get("_class_name")
    except (OSError, json.JSONDecodeError, AttributeError):
        cls = None
    if cls in _RELEASE_CLASSES:
        return _RELEASE_CLASSES[cls] if cls != "WanModel" else "official"
    if (path / "Wan2.2_VAE.pth").exists() or any(path.glob("diffusion_pytorch_model*.safetensors")):
        return "official"
    return None


def import_hint(path: str | os.PathLike) -> str | None:
    """The command that turns the Wan2.2 release at `path` into a checkpoint, or None if it is not one."""
    kind = release_kind(path)
    if kind is None:
        return None
    path = Path(path)
    if kind == "diffusers pipeline":
        dit, vae = path / "transformer", path / "vae"
    elif kind == "official":
        dit, vae = path, path / "Wan2.2_VAE.pth"
    elif kind == "diffusers DiT":
        dit, vae = path, path.parent / "vae"
    else:
        dit, vae = path.parent / "transformer", path
    return (f"{path} is a Wan2.2 release folder ({kind}), not an SV-WAM checkpoint; make one first:\n"
            f"  planner-service import-wan --dit {dit} --vae {vae} OUT")
