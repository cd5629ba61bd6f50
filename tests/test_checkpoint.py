import json
import math
import subprocess
import sys

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from planner_service import cli
from planner_service.checkpoint import (
    CONFIG_FILE,
    INDEX_FILE,
    MANIFEST_FILE,
    SINGLE_FILE,
    CheckpointError,
    branch_sizes,
    default_checkpoint_dir,
    is_video_key,
    load_checkpoint,
    make_demo_checkpoint,
    read_state_dict,
    save_checkpoint,
    strip_checkpoint,
    verify_checkpoint,
    write_manifest,
)
from planner_service.config import preset
from planner_service.model.seeded import seeded_model
from planner_service.model.sv_wam import SVWAM, VIDEO_BRANCH_PREFIXES, keep_fp32
from planner_service.planner import Planner

CFG = preset("tiny")


@pytest.fixture(scope="module")
def tiny_model():
    return seeded_model(CFG, 3)


@pytest.fixture
def ckpt(tmp_path, tiny_model):
    save_checkpoint(tiny_model, CFG, tmp_path / "full", trained=False)
    return tmp_path / "full"


def _actions(model, seed=0):
    x = CFG.dummy_inputs(batch=2, seed=seed)
    noise = torch.randn(2, CFG.action_tokens, CFG.action_dim, generator=torch.Generator().manual_seed(seed))
    return model.sample_actions(x["state"], x["z_ref"], noise)


def _rewrite(ckpt, mutate, file=SINGLE_FILE):
    """Replace one safetensors file by mutate(tensors) and re-seal the manifest, as a buggy writer would."""
    tensors = dict(load_file(ckpt / file))
    mutate(tensors)
    save_file(tensors, ckpt / file, metadata={"format": "pt"})
    write_manifest(ckpt)


# -- round trips ---------------------------------------------------------------------------------------------

def test_save_load_round_trip_gives_identical_tensors_and_config(ckpt, tiny_model):
    model, info = load_checkpoint(ckpt, dtype="float32", branches=("action", "video"))
    assert info.config == CFG and info.branches == ("action", "video") and info.trained is False
    expected = tiny_model.state_dict()
    got = model.state_dict()
    assert got.keys() == expected.keys()
    for k in expected:
        assert got[k].dtype == expected[k].dtype and torch.equal(got[k], expected[k]), k
    assert info.parameters == sum(p.numel() for p in tiny_model.parameters())
    assert info.bytes == sum(t.nbytes for t in expected.values())


def test_sharded_round_trip_matches_single_file(tmp_path, tiny_model):
    info = save_checkpoint(tiny_model, CFG, tmp_path / "sharded", shard_bytes=1 << 20)
    files = sorted(p.name for p in (tmp_path / "sharded").iterdir())
    shards = [f for f in files if f.startswith("model-")]
    assert len(shards) >= 3 and shards[0] == f"model-00001-of-{len(shards):05d}.safetensors"
    index = json.loads((tmp_path / "sharded" / INDEX_FILE).read_text())
    assert set(index["weight_map"]) == set(tiny_model.state_dict())
    assert index["metadata"]["total_size"] == info.bytes
    manifest = json.loads((tmp_path / "sharded" / MANIFEST_FILE).read_text())
    assert set(manifest["files"]) == set(files) - {MANIFEST_FILE}
    model, _ = load_checkpoint(tmp_path / "sharded", dtype="float32", branches=("action", "video"))
    for k, v in tiny_model.state_dict().items():
        assert torch.equal(model.state_dict()[k], v), k


def test_same_model_gives_the_same_sha256_and_seeds_differ(tmp_path):
    a = make_demo_checkpoint(tmp_path / "a", preset="tiny", seed=0)
    b = make_demo_checkpoint(tmp_path / "b", preset="tiny", seed=0)
    c = make_demo_checkpoint(tmp_path / "c", preset="tiny", seed=1)
    assert a.sha256 == b.sha256 != c.sha256
    assert a.trained is False and a.branches == ("action", "video")


def test_a_padded_prompt_checkpoint_loads_attending_its_tokens_and_one_padding_key(tmp_path):
    full = make_demo_checkpoint(tmp_path / "full", preset="tiny", seed=0)
    padded = make_demo_checkpoint(tmp_path / "padded", preset="tiny", seed=0, prompt_tokens=5)
    assert padded.sha256 != full.sha256 and padded.name.endswith("-prompt5")
    model, _ = load_checkpoint(tmp_path / "padded", dtype="float32")
    ctx = model.sv.prompt_context
    assert ctx[:5].abs().min() > 0 and not ctx[5:].any()  # Wan's zero padding after the prompt's tokens
    assert model.prepare().prompt_keys == 6 < preset("tiny").dit.text_len
    assert Planner.from_checkpoint(tmp_path / "padded").card()["prompt_keys"] == 6
    assert Planner.from_checkpoint(tmp_path / "full").card()["prompt_keys"] == 16
    assert cli.main(["make-demo", "--preset", "tiny", "--prompt-tokens", "0", str(tmp_path / "none")]) == 1
    with pytest.raises(CheckpointError, match="1 to 16"):
        make_demo_checkpoint(tmp_path / "long", preset="tiny", prompt_tokens=17)


def test_serving_load_strips_video_branch_without_reading_it(ckpt):
    # Poison every video-branch tensor with NaN: the action-only load with the finite check must not notice.
    _rewrite(ckpt, lambda t: t.update({k: torch.full_like(v, math.nan) for k, v in t.items() if is_video_key(k)}))
    model, info = load_checkpoint(ckpt, dtype="float32", check_finite=True)
    assert info.branches == ("action", "video") and model.branches == ("action",)
    assert not any(is_video_key(k) for k in model.state_dict())
    assert model.dit.head is None and not model.vae.has_decoder
    with pytest.raises(CheckpointError, match="NaN or Inf") as e:
        load_checkpoint(ckpt, dtype="float32", branches=("action", "video"), check_finite=True)
    assert is_video_key(e.value.key) and e.value.file == SINGLE_FILE


def test_zero_copy_load_shares_the_mapped_file_and_converting_load_casts(ckpt):
    sd, _ = read_state_dict(ckpt, dtype=None)
    assert all(t.dtype == torch.float32 for t in sd.values())
    sd16, _ = read_state_dict(ckpt, dtype="bf16")
    for k, t in sd16.items():
        assert t.dtype == (torch.float32 if keep_fp32(k) else torch.bfloat16), k
        assert torch.equal(t, sd[k].to(t.dtype)), k


def test_load_into_bf16_keeps_the_models_fp32_tensors_and_plans(ckpt):
    model, _ = load_checkpoint(ckpt, dtype="bfloat16")
    for k, t in model.state_dict().items():
        assert t.dtype == (torch.float32 if keep_fp32(k) else torch.bfloat16), k
    assert not any(p.requires_grad for p in model.parameters())
    assert torch.isfinite(_actions(model)).all()


def test_strip_deploy_model_gives_the_same_actions_as_the_full_model(tmp_path, ckpt, tiny_model):
    report = strip_checkpoint(ckpt, tmp_path / "deploy")
    deploy_info = verify_checkpoint(tmp_path / "deploy")
    assert deploy_info.branches == ("action",)
    with safe_open(tmp_path / "deploy" / SINGLE_FILE, "pt") as f:
        assert not any(is_video_key(k) for k in f.keys())
    sd = tiny_model.state_dict()
    for p in VIDEO_BRANCH_PREFIXES:
        keys = [k for k in sd if k.startswith(p)]
        assert report.removed[p] == {"tensors": len(keys), "parameters": sum(sd[k].numel() for k in keys),
                                     "bytes": sum(sd[k].nbytes for k in keys)}
    kept = [k for k in sd if not is_video_key(k)]
    assert report.kept["tensors"] == len(kept) and report.kept["bytes"] == sum(sd[k].nbytes for k in kept)

    full, _ = load_checkpoint(ckpt, dtype="float32", branches=("action", "video"))
    deploy, _ = load_checkpoint(tmp_path / "deploy", dtype="float32")
    assert torch.equal(_actions(full, seed=5), _actions(deploy, seed=5))
    with pytest.raises(CheckpointError, match="holds branches"):
        load_checkpoint(tmp_path / "deploy", branches=("action", "video"))


def test_strip_to_bf16_stores_bf16_except_fp32_tensors(tmp_path, ckpt):
    strip_checkpoint(ckpt, tmp_path / "deploy16", dtype="bf16")
    info = verify_checkpoint(tmp_path / "deploy16")
    assert info.weights_dtype == "bfloat16"
    with safe_open(tmp_path / "deploy16" / SINGLE_FILE, "pt") as f:
        for k in f.keys():
            assert f.get_tensor(k).dtype == (torch.float32 if keep_fp32(k) else torch.bfloat16), k
    model, _ = load_checkpoint(tmp_path / "deploy16", dtype="bf16")
    assert torch.isfinite(_actions(model)).all()


def test_save_refuses_an_existing_directory(ckpt, tiny_model):
    with pytest.raises(CheckpointError, match="already exists"):
        save_checkpoint(tiny_model, CFG, ckpt)


def test_video_branch_prefixes_are_exactly_what_the_deploy_model_lacks():
    with torch.device("meta"):
        full, deploy = SVWAM(CFG), SVWAM(CFG, branches=("action",))
    full_keys, deploy_keys = set(full.state_dict()), set(deploy.state_dict())
    assert full_keys - deploy_keys == {k for k in full_keys if is_video_key(k)}
    assert deploy_keys <= full_keys


def test_5b_preset_branch_sizes_match_the_reference_counts():
    sizes = branch_sizes(preset("wan2.2-ti2v-5b"))
    # reference/wan22.md: DiT head 3072*192 + 192 + 2*3072, VAE decoder 555,049,228, conv2 2,352.
    assert sizes["removed_by_prefix"] == {"dit.head.": 596_160, "vae.decoder.": 555_049_228, "vae.conv2.": 2_352}
    assert sizes["removed"]["parameters"] == 555_647_740
    with torch.device("meta"):
        total = sum(p.numel() for p in SVWAM(preset("wan2.2-ti2v-5b")).parameters())
    assert sizes["kept"]["parameters"] + sizes["removed"]["parameters"] == total


# -- each corruption yields its error --------------------------------------------------------------------------

def test_flipped_byte_fails_the_manifest_hash(ckpt):
    path = ckpt / SINGLE_FILE
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256") as e:
        load_checkpoint(ckpt)
    assert e.value.file == SINGLE_FILE
    load_checkpoint(ckpt, verify=False)  # sizes, headers and shapes still agree: only the hash can tell


def test_truncated_file_fails_the_manifest_size(ckpt):
    path = ckpt / SINGLE_FILE
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match="truncated") as e:
        load_checkpoint(ckpt, verify=False)
    assert e.value.file == SINGLE_FILE


def test_truncated_file_with_a_resealed_manifest_fails_the_safetensors_header(ckpt):
    path = ckpt / SINGLE_FILE
    path.write_bytes(path.read_bytes()[:-100])
    write_manifest(ckpt)
    with pytest.raises(CheckpointError, match="corrupt or truncated safetensors") as e:
        load_checkpoint(ckpt)
    assert e.value.file == SINGLE_FILE


def test_garbage_file_is_refused_as_corrupt(ckpt):
    (ckpt / SINGLE_FILE).write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}      " + bytes(64))
    write_manifest(ckpt)
    with pytest.raises(CheckpointError, match="corrupt"):
        verify_checkpoint(ckpt)


def test_missing_tensor_is_named(ckpt):
    _rewrite(ckpt, lambda t: t.pop("sv.action_head.head.weight"))
    with pytest.raises(CheckpointError, match="missing tensor") as e:
        load_checkpoint(ckpt)
    assert e.value.key == "sv.action_head.head.weight"


def test_unexpected_tensor_is_named(ckpt):
    _rewrite(ckpt, lambda t: t.update({"sv.extra": torch.zeros(3)}))
    with pytest.raises(CheckpointError, match="unexpected tensor") as e:
        load_checkpoint(ckpt)
    assert e.value.key == "sv.extra" and e.value.file == SINGLE_FILE


def test_video_tensors_in_a_deploy_checkpoint_are_unexpected(tmp_path, ckpt):
    strip_checkpoint(ckpt, tmp_path / "deploy")
    _rewrite(tmp_path / "deploy", lambda t: t.update({"dit.head.modulation": torch.zeros(1, 2, CFG.dit.dim)}))
    with pytest.raises(CheckpointError, match="unexpected tensor") as e:
        verify_checkpoint(tmp_path / "deploy")
    assert e.value.key == "dit.head.modulation"


def test_shape_mismatch_is_named(ckpt):
    _rewrite(ckpt, lambda t: t.update({"sv.action_embedder.pos": torch.zeros(CFG.action_tokens + 1, CFG.dit.dim)}))
    with pytest.raises(CheckpointError, match=r"shape \[13, 64\], but config.json implies \[12, 64\]") as e:
        load_checkpoint(ckpt)
    assert e.value.key == "sv.action_embedder.pos"


def test_dtype_mismatch_is_named(ckpt):
    key = "dit.blocks.0.ffn.0.weight"
    _rewrite(ckpt, lambda t: t.update({key: t[key].half()}))
    with pytest.raises(CheckpointError, match="dtype float16, but the checkpoint's weights_dtype is float32") as e:
        load_checkpoint(ckpt)
    assert e.value.key == key


def test_config_that_does_not_match_the_tensors_is_refused(ckpt):
    config = json.loads((ckpt / CONFIG_FILE).read_text())
    config["planner"]["dit"]["ffn_dim"] = 256
    (ckpt / CONFIG_FILE).write_text(json.dumps(config))
    write_manifest(ckpt)
    with pytest.raises(CheckpointError, match="config.json implies") as e:
        load_checkpoint(ckpt)
    assert ".ffn." in e.value.key


def test_invalid_config_is_refused(ckpt):
    config = json.loads((ckpt / CONFIG_FILE).read_text())
    config["format_version"] = 99
    (ckpt / CONFIG_FILE).write_text(json.dumps(config))
    write_manifest(ckpt)
    with pytest.raises(CheckpointError, match="format_version 99") as e:
        load_checkpoint(ckpt)
    assert e.value.file == CONFIG_FILE


def test_unlisted_and_missing_files_are_refused(ckpt):
    (ckpt / "notes.txt").write_text("hello")
    with pytest.raises(CheckpointError, match="not listed in manifest.json") as e:
        verify_checkpoint(ckpt)
    assert e.value.file == "notes.txt"
    (ckpt / "notes.txt").unlink()
    (ckpt / CONFIG_FILE).unlink()
    with pytest.raises(CheckpointError, match="listed in manifest.json but missing"):
        verify_checkpoint(ckpt)


def test_index_that_disagrees_with_the_shards_is_refused(tmp_path, tiny_model):
    path = tmp_path / "sharded"
    save_checkpoint(tiny_model, CFG, path, shard_bytes=1 << 20)
    index = json.loads((path / INDEX_FILE).read_text())
    key = "sv.prompt_context"
    other = next(f for f in sorted(set(index["weight_map"].values())) if f != index["weight_map"][key])
    index["weight_map"][key] = other
    (path / INDEX_FILE).write_text(json.dumps(index))
    write_manifest(path)
    with pytest.raises(CheckpointError, match="maps it to") as e:
        verify_checkpoint(path)
    assert e.value.key == key


def test_nan_in_weights_is_refused_only_when_asked(ckpt):
    key = "sv.action_head.head.weight"
    _rewrite(ckpt, lambda t: t[key].view(-1).__setitem__(0, math.inf))
    load_checkpoint(ckpt)
    with pytest.raises(CheckpointError, match="NaN or Inf") as e:
        load_checkpoint(ckpt, check_finite=True)
    assert e.value.key == key
    with pytest.raises(CheckpointError, match="NaN or Inf"):
        verify_checkpoint(ckpt, check_finite=True)


def test_fp32_values_that_overflow_bf16_are_caught_after_the_cast(ckpt):
    key = "dit.blocks.0.ffn.0.weight"  # cast to fp16 (not kept fp32): 1e6 overflows float16
    _rewrite(ckpt, lambda t: t[key].view(-1).__setitem__(0, 1e6))
    load_checkpoint(ckpt, dtype="float32", check_finite=True)
    with pytest.raises(CheckpointError, match="as float16"):
        load_checkpoint(ckpt, dtype="float16", check_finite=True)


# -- the embedded default and the command line ------------------------------------------------------------------

def test_default_checkpoint_is_made_once_from_a_fixed_seed_and_is_untrained(tmp_path):
    path = default_checkpoint_dir(tmp_path)
    info = verify_checkpoint(path)
    assert path == tmp_path / "demo" and info.trained is False and info.config.name == "demo"
    assert info.branches == ("action", "video")
    mtime = (path / MANIFEST_FILE).stat().st_mtime_ns
    assert default_checkpoint_dir(tmp_path) == path and (path / MANIFEST_FILE).stat().st_mtime_ns == mtime
    assert [p.name for p in tmp_path.iterdir()] == ["demo"]  # no temp directory left behind


def test_cli_inspect_prints_json_and_fails_on_a_bad_checkpoint(ckpt, capsys):
    assert cli.main(["inspect", str(ckpt), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    info = verify_checkpoint(ckpt)
    assert out["sha256"] == info.sha256 and out["parameters"] == info.parameters and out["bytes"] == info.bytes
    assert out["branches"] == ["action", "video"] and out["trained"] is False and out["dtype"] == "float32"
    (ckpt / SINGLE_FILE).write_bytes((ckpt / SINGLE_FILE).read_bytes()[:-1])
    assert cli.main(["inspect", str(ckpt)]) == 1
    assert SINGLE_FILE in capsys.readouterr().err


def test_cli_make_demo_and_strip_report_what_they_wrote(tmp_path, capsys):
    assert cli.main(["make-demo", "--preset", "tiny", "--seed", "2", str(tmp_path / "demo")]) == 0
    assert "trained false" in capsys.readouterr().out
    assert cli.main(["strip", str(tmp_path / "demo"), str(tmp_path / "deploy"), "--dtype", "bf16"]) == 0
    out = capsys.readouterr().out
    assert all(p in out for p in VIDEO_BRANCH_PREFIXES) and "kept" in out and "bfloat16" in out
    assert verify_checkpoint(tmp_path / "deploy").branches == ("action",)
    assert cli.main(["strip", str(tmp_path / "demo"), str(tmp_path / "deploy")]) == 1  # exists: refused


def test_strip_to_bf16_writes_the_dtype_it_serves_in_its_config(tmp_path, ckpt):
    assert verify_checkpoint(ckpt).config.dtype == "float32"
    strip_checkpoint(ckpt, tmp_path / "deploy", dtype="bf16")
    info = verify_checkpoint(tmp_path / "deploy")
    assert info.weights_dtype == "bfloat16" and info.config.dtype == "bfloat16"
    model, _ = load_checkpoint(tmp_path / "deploy")  # the config's dtype: served as bf16, not upcast
    assert model.dit.blocks[0].ffn[0].weight.dtype == torch.bfloat16
    strip_checkpoint(ckpt, tmp_path / "kept")  # no cast: the config keeps its dtype
    assert verify_checkpoint(tmp_path / "kept").config.dtype == "float32"


def _release_folders(root):
    official = root / "Wan2.2-TI2V-5B"
    official.mkdir()
    (official / "config.json").write_text(json.dumps({"_class_name": "WanModel", "dim": 3072}))
    (official / "Wan2.2_VAE.pth").write_bytes(b"")
    pipeline = root / "Wan2.2-TI2V-5B-Diffusers"
    for sub, cls in (("transformer", "WanTransformer3DModel"), ("vae", "AutoencoderKLWan")):
        (pipeline / sub).mkdir(parents=True)
        (pipeline / sub / "config.json").write_text(json.dumps({"_class_name": cls}))
    (pipeline / "model_index.json").write_text("{}")
    return official, pipeline


def test_cli_inspect_and_verify_on_a_wan_release_folder_say_to_run_import_wan(tmp_path, capsys):
    official, pipeline = _release_folders(tmp_path)
    for command in ("inspect", "verify"):
        assert cli.main([command, str(official)]) == 1
        err = capsys.readouterr().err
        assert "Wan2.2 release folder (official)" in err and "manifest.json: missing" not in err
        assert f"planner-service import-wan --dit {official} --vae {official / 'Wan2.2_VAE.pth'} OUT" in err
    assert cli.main(["inspect", str(pipeline)]) == 1
    assert f"--dit {pipeline / 'transformer'} --vae {pipeline / 'vae'}" in capsys.readouterr().err
    assert cli.main(["inspect", str(pipeline / "vae")]) == 1
    assert "(diffusers VAE)" in capsys.readouterr().err
    assert cli.main(["inspect", str(tmp_path)]) == 1  # an unrelated folder: the checkpoint error itself
    assert "manifest.json: missing" in capsys.readouterr().err


def test_cli_verify_checks_hashes_headers_and_values_and_exits_1_on_a_bad_checkpoint(tmp_path, capsys):
    make_demo_checkpoint(tmp_path / "ok", preset="tiny", seed=3)
    assert cli.main(["verify", str(tmp_path / "ok")]) == 0
    out = capsys.readouterr().out
    assert "ok  every tensor finite" in out and "verified" in out and verify_checkpoint(tmp_path / "ok").sha256 in out
    assert cli.main(["verify", str(tmp_path / "ok"), "--json", "--quick"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] is True and len(report["checks"]) == 3
    (tmp_path / "ok" / SINGLE_FILE).write_bytes((tmp_path / "ok" / SINGLE_FILE).read_bytes()[:-1])
    assert cli.main(["verify", str(tmp_path / "ok")]) == 1
    assert SINGLE_FILE in capsys.readouterr().err


def test_cli_output_survives_a_reader_that_closes_the_pipe(tmp_path):
    make_demo_checkpoint(tmp_path / "ckpt", preset="tiny", seed=4)
    # `true` exits at once: the pipe is closed before the command (seconds of imports) writes a byte.
    for flags in ("", "--json"):
        run = subprocess.run(["bash", "-c", f"{sys.executable} -m planner_service.cli inspect {flags} "
                                            f"{tmp_path / 'ckpt'} | true; echo ${{PIPESTATUS[0]}}"],
                             capture_output=True, text=True, timeout=120)
        assert "Traceback" not in run.stderr and "BrokenPipe" not in run.stderr, run.stderr
        assert run.stdout.strip() == str(cli.EXIT_BROKEN_PIPE)
