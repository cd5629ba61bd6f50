"""Per-camera attention (`explain`): the key map from the mosaic layout, the shares against the masked joint forward's
probabilities, the default path untouched, the engines that refuse it, and its forms through the service (multipart,
JSON, streaming, OIP) and the client."""

import base64

import httpx
import numpy as np
import pytest
import torch

from planner_service import explain
from planner_service.client import PlannerClient, PlannerError, sample_ego_states, sample_images
from planner_service.config import ConfigError, preset
from planner_service.demo.action_attention import velocity_and_attention
from planner_service.demo.explain_view import BAR_COLOR, GRID, draw_shares
from planner_service.engine import Engine
from planner_service.model.seeded import seeded_model
from planner_service.model.sv_wam import PrefixCache
from planner_service.server import oip

CFG = preset("tiny")
EGO = sample_ego_states()


@pytest.fixture(scope="module")
def engine():
    eng = Engine(seeded_model(CFG))
    yield eng
    eng.release()


@pytest.fixture(scope="module")
def images():
    return sample_images(130, 74)


def test_key_groups_follow_the_mosaic_views_and_the_reference_frames():
    model = seeded_model(CFG)
    lh, lw = CFG.latent_hw
    view_w = lw // len(CFG.cameras)  # latent columns per camera view
    groups = explain.key_groups(CFG)
    assert groups.shape == (CFG.prefix_tokens + CFG.action_tokens,)
    assert groups[:CFG.history].eq(0).all() and groups[CFG.prefix_tokens:].eq(explain.num_groups(CFG) - 1).all()
    for c in range(len(CFG.cameras)):
        for f in range(CFG.ref_latent_frames):
            z = torch.zeros(1, CFG.vae.z_dim, CFG.ref_latent_frames, lh, lw)
            z[:, :, f, :, c * view_w:(c + 1) * view_w] = 1.0  # only this camera's view in this latent frame
            tokens, _ = model.dit.patchify(z)  # (1, ref_tokens, D)
            lit = (tokens[0] - model.dit.patchify(torch.zeros_like(z))[0][0]).abs().sum(-1) > 0
            assert torch.equal(groups[CFG.history:CFG.prefix_tokens] == 1 + c * CFG.ref_latent_frames + f, lit)


def test_a_camera_whose_keys_match_the_queries_takes_the_attention():
    torch.manual_seed(0)
    dominant = CFG.cameras.index("rear_left")
    groups, count = explain.key_groups(CFG), explain.num_groups(CFG)
    cache = PrefixCache.allocate(CFG, 1, torch.float32, "cpu")
    d = CFG.dit
    queries = [torch.randn(1, d.num_heads, CFG.action_tokens, d.head_dim) for _ in range(d.num_layers)]
    cache.k.normal_(0, 0.1)
    own = (groups >= 1 + dominant * CFG.ref_latent_frames) & (groups < 1 + (dominant + 1) * CFG.ref_latent_frames)
    for i, q in enumerate(queries):
        cache.k[i, :, :, own] = 10 * q.mean(2, keepdim=True)  # keys along the queries' mean direction
    shares = explain.layer_shares(queries, cache, groups, count)  # (1, layers, groups)
    answer = explain.attention_answer(shares, CFG)  # the one request's layers as one step
    totals = explain.camera_totals(answer)
    assert max(totals, key=totals.get) == "rear_left" and totals["rear_left"] > 0.5


def test_shares_equal_the_masked_joint_forwards_attention_probabilities(engine):
    x = CFG.dummy_inputs(batch=2, seed=3)
    actions, shares = engine.generate_explained(x["state"], x["z_ref"], x["a_t"])
    assert shares.shape == (2, CFG.num_steps, CFG.dit.num_layers, explain.num_groups(CFG))
    torch.testing.assert_close(shares.sum(-1), torch.ones(2, CFG.num_steps, CFG.dit.num_layers))
    reference = seeded_model(CFG, inference=False).requires_grad_(False)  # the training forward, plain PyTorch
    a_t, groups, count = x["a_t"], explain.key_groups(CFG), explain.num_groups(CFG)
    for step, (t, t_next) in enumerate(zip(CFG.schedule()[:-1], CFG.schedule()[1:])):
        v, weights = velocity_and_attention(reference, x["state"], x["z_ref"], a_t, t)  # (B, H, A, Lp + A) per block
        want = torch.stack([explain.group_shares(w, groups, count) for w in weights], dim=1)
        torch.testing.assert_close(shares[:, step], want, atol=1e-5, rtol=0)
        a_t = a_t + (t_next - t) * v
    torch.testing.assert_close(actions, a_t, atol=1e-5, rtol=0)


def test_explain_leaves_the_actions_and_the_default_path_bitwise_unchanged(engine):
    x = CFG.dummy_inputs(batch=1, seed=5)
    plain = engine.generate(x["state"], x["z_ref"], x["a_t"])
    explained, _ = engine.generate_explained(x["state"], x["z_ref"], x["a_t"])
    assert torch.equal(plain, explained)
    assert torch.equal(engine.generate(x["state"], x["z_ref"], x["a_t"]), plain)
    cache = engine.model.encode_prefix(x["state"], x["z_ref"])
    queries: list = []
    with_queries = engine.model.action_velocity(cache, x["a_t"], 1.0, queries)
    assert torch.equal(with_queries, engine.model.action_velocity(cache, x["a_t"], 1.0))
    assert len(queries) == CFG.dit.num_layers


def test_the_compiled_engine_refuses_to_explain():
    eng = Engine(seeded_model(CFG), mode="compile")
    try:
        assert not eng.explains
        x = CFG.dummy_inputs(batch=1)
        with pytest.raises(ConfigError, match="eager"):
            eng.generate_explained(x["state"], x["z_ref"], x["a_t"])
    finally:
        eng.release()


def check_attention(attention, cfg=CFG):
    assert len(attention["steps"]) == cfg.num_steps
    for step in attention["steps"]:
        assert list(step["cameras"]) == list(cfg.cameras)
        assert all(len(v) == cfg.ref_latent_frames for v in step["cameras"].values())
        total = step["state"] + step["actions"] + sum(sum(v) for v in step["cameras"].values())
        assert total == pytest.approx(1.0, abs=1e-5)


def test_multipart_and_json_plans_explain_on_request_and_keep_their_trajectory(served, images):
    with PlannerClient(served.url) as c:
        plain = c.plan(images, EGO, seed=7)
        told = c.plan(images, EGO, seed=7, explain=True)
        layered = c.plan(images, EGO, seed=7, explain="layers")
    assert plain.attention is None and plain.trajectory == told.trajectory
    check_attention(told.attention.model_dump())
    assert told.attention.steps[0].layers is None and len(layered.attention.steps[0].layers) == CFG.dit.num_layers
    body = {"ego_states": EGO, "seed": 7, "explain": True,
            "images": {k: base64.b64encode(v).decode() for k, v in images.items()}}
    r = httpx.post(served.url + "/v1/plan", json=body, timeout=30)
    assert r.status_code == 200, r.text
    assert r.json()["attention"] == told.attention.model_dump(exclude_none=True)
    r = httpx.post(served.url + "/v1/plan", json={**body, "explain": 1}, timeout=30)
    assert r.status_code == 422, r.text


def test_streaming_frames_explain_on_request(served, images):
    current = {c: images[f"{c}_3"] for c in CFG.cameras}
    with PlannerClient(served.url) as c:
        r = c.plan_vehicle("explainer", current, EGO[-1], timestamp=1.0, explain=True)
        check_attention(r.attention.model_dump())
        assert c.plan_vehicle("explainer", current, EGO[-1], timestamp=1.5).attention is None
        c.end_session("explainer")


def test_oip_answers_the_attention_output_only_when_requested(served, images):
    cfg = served.rt.planner.cfg
    url = f"{served.url}/v2/models/{served.rt.model_info['name']}/infer"
    inputs = [{"name": "images", "shape": [24], "datatype": "BYTES",
               "data": [base64.b64encode(images[k]).decode() for k in oip.image_keys(cfg)]},
              {"name": "ego_states", "shape": [cfg.history, 8], "datatype": "FP32",
               "data": [[0.0, 1.0, 0.0, 0.0, 8.0, 0.0, 0.0, 0.0]] * cfg.history},
              {"name": "seed", "shape": [1], "datatype": "INT64", "data": [7]}]
    r = httpx.post(url, json={"inputs": inputs}, timeout=30)
    assert r.status_code == 200 and "attention" not in {o["name"] for o in r.json()["outputs"]}, r.text
    r = httpx.post(url, json={"inputs": inputs, "outputs": [{"name": "trajectory"}, {"name": "attention"}]}, timeout=30)
    assert r.status_code == 200, r.text
    out = {o["name"]: o for o in r.json()["outputs"]}
    groups = explain.num_groups(cfg)
    assert out["attention"]["shape"] == [cfg.num_steps, groups]
    rows = np.asarray(out["attention"]["data"], np.float32).reshape(cfg.num_steps, groups)
    np.testing.assert_allclose(rows.sum(1), 1.0, atol=1e-5)


def test_an_engine_that_cannot_explain_answers_400_naming_the_engine(served, images, monkeypatch):
    monkeypatch.setattr(served.rt.planner.engine, "mode", "compile")  # what a compiled server's engine says
    with PlannerClient(served.url) as c:
        with pytest.raises(PlannerError) as err:
            c.plan(images, EGO, seed=7, explain=True)
        assert err.value.status == 400 and err.value.code == "explain_unsupported"
        assert "eager" in err.value.message and "compile" in err.value.message


def test_drive_draws_the_largest_share_as_the_longest_bar_under_its_view():
    cams = {c: [0.02, 0.03] for c in CFG.cameras}
    cams["rear_left"] = [0.2, 0.3]
    attention = {"steps": [{"state": 0.1, "actions": 0.1, "cameras": cams}] * 2}
    panel = np.zeros((360, 1320, 3), np.uint8)  # drive.panel's size: 2 x 3 tiles of 320 x 180, a 360 px BEV
    draw_shares(panel, attention, 320, 180)
    lit = {cam: int((panel[(r + 1) * 180 - 2, c * 320:(c + 1) * 320] == BAR_COLOR).all(-1).sum())
           for r, row in enumerate(GRID) for c, cam in enumerate(row)}
    assert max(lit, key=lit.get) == "rear_left" and lit["rear_left"] == 320 and lit["front"] < 40
    assert panel[:, 960:].any()  # the chart on the bird's-eye view
