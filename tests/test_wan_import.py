import dataclasses
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from planner_service import cli
from planner_service.checkpoint import CheckpointError, load_checkpoint, verify_checkpoint
from planner_service.checkpoint.wan import DATA, import_wan, rename_dit_key, rename_vae_key
from planner_service.config import preset
from planner_service.model.dit import WanDiT
from planner_service.model.sv_wam import init_weights
from planner_service.model.vae import WanVAE

CFG = preset("tiny")
DIT_TABLE = json.loads((DATA / "wan22_dit_official_to_diffusers.json").read_text())
VAE_TABLE = json.loads((DATA / "wan22_vae_official_to_diffusers.json").read_text())


def _to_diffusers_dit(key: str) -> str:
    """Official -> diffusers with the 5B table, any block index (the test-side direction of the mapping)."""
    if key.startswith("blocks."):
        n, rest = key.split(".", 2)[1:]
        return DIT_TABLE[f"blocks.0.{rest}"].replace("blocks.0.", f"blocks.{n}.", 1)
    return DIT_TABLE[key]


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    """Fake Wan2.2 releases of the tiny preset in both layouts, holding the same random weights."""
    root = tmp_path_factory.mktemp("wan")
    dit = init_weights(WanDiT(CFG.dit), seed=11).state_dict()
    vae = init_weights(WanVAE(CFG.vae), seed=12).state_dict()
    d = CFG.dit
    # Official: DiT shards + index + config.json; VAE as a pickled plain state dict.
    off = root / "official"
    off.mkdir()
    keys = list(dit)
    halves = {"diffusion_pytorch_model-00001-of-00002.safetensors": keys[: len(keys) // 2],
              "diffusion_pytorch_model-00002-of-00002.safetensors": keys[len(keys) // 2:]}
    for name, ks in halves.items():
        save_file({k: dit[k].contiguous() for k in ks}, off / name)
    (off / "diffusion_pytorch_model.safetensors.index.json").write_text(json.dumps({
        "metadata": {"total_size": sum(t.nbytes for t in dit.values())},
        "weight_map": {k: name for name, ks in halves.items() for k in ks}}))
    (off / "config.json").write_text(json.dumps({
        "_class_name": "WanModel", "model_type": "ti2v", "dim": d.dim, "ffn_dim": d.ffn_dim, "freq_dim": d.freq_dim,
        "in_dim": d.in_dim, "out_dim": d.out_dim, "num_heads": d.num_heads, "num_layers": d.num_layers,
        "text_len": d.text_len, "eps": d.eps}))
    torch.save(vae, off / "Wan2.2_VAE.pth")
    # Diffusers: transformer/ and vae/ folders with renamed keys.
    tr, vd = root / "diffusers" / "transformer", root / "diffusers" / "vae"
    tr.mkdir(parents=True)
    vd.mkdir()
    save_file({_to_diffusers_dit(k): v.contiguous() for k, v in dit.items()}, tr / "diffusion_pytorch_model.safetensors")
    (tr / "config.json").write_text(json.dumps({
        "_class_name": "WanTransformer3DModel", "num_attention_heads": d.num_heads,
        "attention_head_dim": d.head_dim, "ffn_dim": d.ffn_dim, "num_layers": d.num_layers,
        "in_channels": d.in_dim, "out_channels": d.out_dim, "freq_dim": d.freq_dim, "text_dim": d.text_dim,
        "eps": d.eps, "patch_size": list(d.patch_size), "rope_max_seq_len": d.rope_max_positions,
        "qk_norm": "rms_norm_across_heads", "cross_attn_norm": True}))
    save_file({VAE_TABLE[k]: v.contiguous() for k, v in vae.items()}, vd / "diffusion_pytorch_model.safetensors")
    v = CFG.vae
    (vd / "config.json").write_text(json.dumps({
        "_class_name": "AutoencoderKLWan", "base_dim": v.dim, "decoder_base_dim": v.dec_dim, "z_dim": v.z_dim,
        "dim_mult": list(v.dim_mult), "num_res_blocks": v.num_res_blocks,
        "temperal_downsample": list(v.temporal_downsample), "latents_mean": list(v.latents_mean),
        "latents_std": list(v.latents_std), "is_residual": True}))
    return {"root": root, "dit": dit, "vae": vae, "official": (off, off / "Wan2.2_VAE.pth"), "diffusers": (tr, vd)}


def _plan(model, seed=0):
    x = CFG.dummy_inputs(batch=1, seed=seed)
    noise = torch.randn(1, CFG.action_tokens, CFG.action_dim, generator=torch.Generator().manual_seed(seed))
    return model.sample_actions(x["state"], x["z_ref"], noise)


def test_diffusers_names_map_back_to_every_official_5b_key():
    for official, diffusers in DIT_TABLE.items():
        assert rename_dit_key(diffusers) == official
    for official, diffusers in VAE_TABLE.items():
        assert rename_vae_key(diffusers) == official
    assert rename_dit_key("blocks.57.attn2.to_out.0.weight") == "blocks.57.cross_attn.o.weight"


def test_import_official_layout_keeps_the_backbone_and_plans(release, tmp_path):
    dit_dir, vae_file = release["official"]
    info = import_wan(dit_dir, vae_file, tmp_path / "ckpt", preset_name="tiny", seed=0)
    assert info.trained is False and info.branches == ("action", "video") and info.config == CFG
    model, _ = load_checkpoint(tmp_path / "ckpt", dtype="float32", branches=("action", "video"))
    sd = model.state_dict()
    for k, v in release["dit"].items():
        assert torch.equal(sd[f"dit.{k}"], v), k
    for k, v in release["vae"].items():
        assert torch.equal(sd[f"vae.{k}"], v), k
    assert torch.equal(sd["sv.prompt_context"], torch.zeros(CFG.dit.text_len, CFG.dit.text_dim))
    assert sd["sv.action_head.modulation"].abs().sum() > 0  # fresh seeded sv.* tensors, not zeros
    deploy, _ = load_checkpoint(tmp_path / "ckpt", dtype="float32")
    a = _plan(deploy)
    assert a.shape == (1, CFG.action_tokens, CFG.action_dim) and torch.isfinite(a).all()


def test_import_diffusers_layout_gives_the_same_checkpoint_as_official(release, tmp_path):
    off = import_wan(*release["official"], tmp_path / "off", preset_name="tiny", seed=4)
    dif = import_wan(*release["diffusers"], tmp_path / "dif", preset_name="tiny", seed=4)
    assert dif.sha256 == off.sha256  # same bytes in every file, config included
    m_off, _ = load_checkpoint(tmp_path / "off", dtype="float32")
    m_dif, _ = load_checkpoint(tmp_path / "dif", dtype="float32")
    assert torch.equal(_plan(m_off, 3), _plan(m_dif, 3))


def test_import_zero_pads_a_given_prompt_context(release, tmp_path):
    ctx = torch.randn(5, CFG.dit.text_dim)
    save_file({"context": ctx}, tmp_path / "prompt.safetensors")
    import_wan(*release["official"], tmp_path / "ckpt", prompt_context=tmp_path / "prompt.safetensors",
               preset_name="tiny")
    model, _ = load_checkpoint(tmp_path / "ckpt", dtype="float32")
    pc = model.sv.prompt_context
    assert torch.equal(pc[:5], ctx) and torch.equal(pc[5:], torch.zeros_like(pc[5:]))
    save_file({"context": torch.randn(CFG.dit.text_len + 1, CFG.dit.text_dim)}, tmp_path / "long.safetensors")
    with pytest.raises(CheckpointError, match="prompt context has shape"):
        import_wan(*release["official"], tmp_path / "bad", prompt_context=tmp_path / "long.safetensors",
                   preset_name="tiny")


def test_import_refuses_a_release_config_that_disagrees_with_its_tensors(release, tmp_path):
    off, vae_file = release["official"]
    bad = tmp_path / "dit"
    bad.mkdir()
    for p in off.iterdir():
        if p.suffix != ".pth":
            (bad / p.name).write_bytes(p.read_bytes())
    config = json.loads((bad / "config.json").read_text())
    config["ffn_dim"] = 2 * config["ffn_dim"]
    (bad / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="the config implies") as e:
        import_wan(bad, vae_file, tmp_path / "ckpt", preset_name="tiny")
    assert e.value.path == bad and ".ffn." in e.value.key
    assert not (tmp_path / "ckpt").exists()


class _NotATensor:
    pass


def test_vae_pickle_is_read_weights_only(release, tmp_path):
    torch.save({"encoder.conv1.weight": _NotATensor()}, tmp_path / "evil.pth")
    with pytest.raises(CheckpointError, match="weights-only"):
        import_wan(release["official"][0], tmp_path / "evil.pth", tmp_path / "ckpt", preset_name="tiny")


def test_cli_import_wan_writes_a_verified_untrained_checkpoint(release, tmp_path, capsys):
    dit_dir, vae_dir = release["diffusers"]
    assert cli.main(["import-wan", "--dit", str(dit_dir), "--vae", str(vae_dir), "--preset", "tiny",
                     "--dtype", "bf16", str(tmp_path / "ckpt")]) == 0
    assert "trained false" in capsys.readouterr().out
    info = verify_checkpoint(tmp_path / "ckpt")
    assert info.weights_dtype == "bfloat16" and Path(info.path) == tmp_path / "ckpt"


def _to_diffusers_vae(key: str, num_res_blocks: int) -> str:
    """Official -> diffusers for a VAE of any num_res_blocks (the test-side direction of the mapping): a stage's
    blocks are looked up at the 5B table's indices (resnet 0, resnet 1, the sampler at 2 / 3) and moved back."""
    parts = key.split(".")
    if parts[0] in ("encoder", "decoder") and parts[1] in ("downsamples", "upsamples") and len(parts) > 4:
        decoder, j = parts[0] == "decoder", int(parts[4])
        resnets = num_res_blocks + decoder
        probe = (2 + decoder) if j == resnets else min(j, 1)
        name = VAE_TABLE[".".join([*parts[:4], str(probe), *parts[5:]])]
        return name if j == resnets else name.replace(f"resnets.{probe}.", f"resnets.{j}.", 1)
    return VAE_TABLE[key]


@pytest.mark.parametrize("num_res_blocks", [1, 3])
def test_import_derives_the_vae_layout_from_num_res_blocks_in_both_layouts(release, tmp_path, num_res_blocks):
    vae_cfg = dataclasses.replace(CFG.vae, num_res_blocks=num_res_blocks)
    vae = init_weights(WanVAE(vae_cfg), seed=13).state_dict()
    (tmp_path / "vae").mkdir()
    save_file({_to_diffusers_vae(k, num_res_blocks): v.contiguous() for k, v in vae.items()},
              tmp_path / "vae" / "diffusion_pytorch_model.safetensors")
    config = {"_class_name": "AutoencoderKLWan", "base_dim": vae_cfg.dim, "decoder_base_dim": vae_cfg.dec_dim,
              "z_dim": vae_cfg.z_dim, "dim_mult": list(vae_cfg.dim_mult), "num_res_blocks": num_res_blocks,
              "temperal_downsample": list(vae_cfg.temporal_downsample)}
    (tmp_path / "vae" / "config.json").write_text(json.dumps(config))
    torch.save(vae, tmp_path / "Wan2.2_VAE.pth")  # official: no config, the layout comes from the tensor names
    dif = import_wan(release["diffusers"][0], tmp_path / "vae", tmp_path / "dif", preset_name="tiny", seed=1)
    off = import_wan(release["official"][0], tmp_path / "Wan2.2_VAE.pth", tmp_path / "off", preset_name="tiny",
                     seed=1)
    assert dif.config.vae.num_res_blocks == off.config.vae.num_res_blocks == num_res_blocks
    model, _ = load_checkpoint(tmp_path / "dif", dtype="float32", branches=("action", "video"))
    sd = model.state_dict()
    for k, v in vae.items():
        assert torch.equal(sd[f"vae.{k}"], v), k
    m_off, _ = load_checkpoint(tmp_path / "off", dtype="float32")
    assert torch.equal(_plan(m_off, 2), _plan(load_checkpoint(tmp_path / "dif", dtype="float32")[0], 2))
    # a config.json that disagrees with its tensors is refused by name
    (tmp_path / "vae" / "config.json").write_text(json.dumps({**config, "num_res_blocks": 2}))
    with pytest.raises(CheckpointError, match=f"num_res_blocks 2, the tensors hold {num_res_blocks}"):
        import_wan(release["diffusers"][0], tmp_path / "vae", tmp_path / "bad", preset_name="tiny")


def test_a_vae_key_outside_the_derived_layout_is_refused_by_name(release, tmp_path):
    vae = {_to_diffusers_vae(k, 2): v.contiguous() for k, v in release["vae"].items()}
    vae["encoder.down_blocks.0.resnets.0.extra.weight"] = torch.zeros(1)
    (tmp_path / "vae").mkdir()
    save_file(vae, tmp_path / "vae" / "diffusion_pytorch_model.safetensors")
    with pytest.raises(CheckpointError, match="num_res_blocks 2") as e:
        import_wan(release["diffusers"][0], tmp_path / "vae", tmp_path / "ckpt", preset_name="tiny")
    assert e.value.key == "encoder.down_blocks.0.resnets.0.extra.weight"
