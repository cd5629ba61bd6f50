"""The action head refit experiment (benchmarks/experiments/demo_head_refit.py): the least-squares refit of the
action head's last Linear recovers a linear map exactly, weighs rows as repeating them would, lowers the flow loss
on the model's own features, keeps every other tensor (and every row not asked for) bitwise, and gives a
checkpoint that loads, verifies and plans; on the seeded tiny checkpoint with one rendered episode."""

import pytest
import torch

from planner_service.checkpoint import read_config, verify_checkpoint, write_manifest
from benchmarks.experiments.demo_head_refit import HEAD, HeadFitConfig, check_rest, fit, fit_linear
from planner_service.planner import Planner

FAST = HeadFitConfig(episodes=1, samples_per_episode=3, draws=2, jobs=1)


@pytest.fixture(scope="module")
def refitted(ckpt, tmp_path_factory):
    return fit(ckpt, tmp_path_factory.mktemp("head") / "refit", FAST)


def test_fit_linear_recovers_a_linear_map():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(500, 16, generator=g)
    w, b = torch.randn(3, 16, generator=g), torch.randn(3, generator=g)
    weight, bias = fit_linear(x, x @ w.T + b, ridge=0.0)
    assert torch.allclose(weight, w, atol=1e-4) and torch.allclose(bias, b, atol=1e-4)


def test_weighted_fit_linear_equals_repeating_the_weighted_rows():
    g = torch.Generator().manual_seed(1)
    x, y = torch.randn(200, 8, generator=g), torch.randn(200, 3, generator=g)
    w = torch.ones(200)
    w[:50] = 4.0
    weighted = fit_linear(x, y, 0.0, w)
    repeated = fit_linear(torch.cat([x, *[x[:50]] * 3]), torch.cat([y, *[y[:50]] * 3]), 0.0)
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(weighted, repeated))


def test_a_blend_of_zero_writes_the_trained_layer_back(ckpt, tmp_path):
    from dataclasses import replace
    out = fit(ckpt, tmp_path / "same", replace(FAST, blend=0.0), work=tmp_path / "work")
    from safetensors.torch import load_file
    a, b = load_file(ckpt / "model.safetensors"), load_file(out / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in HEAD)
    record = read_config(out)["training"]["head_fit"]
    assert record["flow_loss_after"] == record["flow_loss_before"]


def test_rows_not_asked_for_keep_the_trained_layer(ckpt, refitted, tmp_path):
    from dataclasses import replace
    from safetensors.torch import load_file
    out = fit(ckpt, tmp_path / "dx", replace(FAST, rows="0"), work=tmp_path / "work")
    a, b, full = (load_file(p / "model.safetensors") for p in (ckpt, out, refitted))
    for k in HEAD:
        assert torch.equal(b[k][1:], a[k][1:]) and torch.equal(b[k][:1], full[k][:1])


def test_the_refit_lowers_the_flow_loss_and_is_recorded(refitted, ckpt):
    record = read_config(refitted)["training"]["head_fit"]
    assert record["flow_loss_after"] <= record["flow_loss_before"]
    assert record["feature_rows"] == record["samples"] * FAST.draws * 12 and record["from"]["path"] == str(ckpt)
    assert read_config(refitted)["branches"] == read_config(ckpt)["branches"]


def test_only_the_head_linear_changes_and_the_checkpoint_plans(refitted, ckpt):
    check_rest(ckpt, refitted)  # raises on any other difference
    verify_checkpoint(refitted)
    from safetensors.torch import load_file
    a, b = load_file(ckpt / "model.safetensors"), load_file(refitted / "model.safetensors")
    assert not torch.equal(a[HEAD[0]], b[HEAD[0]])
    planner = Planner.from_checkpoint(refitted)
    x = planner.cfg.dummy_inputs(batch=1, seed=2)
    plan = planner.plan(x["mosaics"].numpy(), x["ego_states"].numpy(), [3])[0]
    assert plan.poses.shape == (12, 3) and torch.isfinite(torch.as_tensor(plan.poses)).all()


def test_check_rest_refuses_any_other_change(refitted, ckpt, tmp_path):
    import shutil
    from safetensors.torch import load_file, save_file
    bad = tmp_path / "bad"
    shutil.copytree(refitted, bad)
    sd = load_file(bad / "model.safetensors")
    key = next(k for k in sd if k not in HEAD and sd[k].is_floating_point())
    sd[key] = sd[key] + 1
    save_file(sd, bad / "model.safetensors")
    write_manifest(bad)  # a consistent checkpoint, one tensor changed
    with pytest.raises(ValueError):
        check_rest(ckpt, bad)
