"""Imagined future views (`imagine`): the joint path's actions are the deployed path's within the self-check tolerance,
a deploy checkpoint is refused naming `strip`, the CLI's pictures, `/v1/imagine` (JSON, multipart, off by default)
and the client, on a seeded tiny two-branch checkpoint."""

import base64
import json

import cv2
import httpx
import numpy as np
import pytest

from benchmarks.experiments.imagine_quality import evaluate, frame_scores, markdown
from planner_service import cli, imagine
from planner_service.checkpoint import strip_checkpoint
from planner_service.client import PlannerClient, PlannerError, sample_ego_states, sample_images
from planner_service.config import ConfigError, self_check_tolerance
from planner_service.geometry import normalize_state
from planner_service.planner import Planner
from planner_service.preprocess import reference_patches

EGO = sample_ego_states()


@pytest.fixture(scope="module")
def planner(ckpt):
    return Planner.from_checkpoint(ckpt, imagine=True)


@pytest.fixture(scope="module")
def deploy(ckpt, tmp_path_factory):
    out = tmp_path_factory.mktemp("deploy") / "tiny-deploy"
    strip_checkpoint(ckpt, out)
    return out


@pytest.fixture(scope="module")
def images():
    return sample_images(130, 74)


def test_the_joint_path_gives_the_deployed_actions_within_the_self_check_tolerance(planner):
    cfg = planner.cfg
    x = cfg.dummy_inputs(batch=2, seed=4)
    state = normalize_state(x["ego_states"], cfg)
    z_ref = planner.model.vae.encode_patches(reference_patches(x["mosaics"].numpy(), planner.model.vae.dtype))
    seeds = [5, 6]
    noise_a, noise_z = imagine.joint_noise(cfg, seeds)
    joint, z_fut = imagine.joint_sample(planner.model, state, z_ref, noise_a, noise_z)
    deployed = planner.engine.generate(state, z_ref, noise_a)
    rel = float((joint - deployed).abs().max() / deployed.abs().max())
    assert rel <= self_check_tolerance(planner.dtype_name)
    assert z_fut.shape == (2, cfg.vae.z_dim, cfg.fut_latent_frames, *cfg.latent_hw)
    plans = planner.plan(x["mosaics"].numpy(), x["ego_states"].numpy(), seeds, imagine=[True, False])
    assert plans[0].future.shape == (cfg.future_frames, cfg.view_height, cfg.mosaic_width, 3)
    assert plans[0].future.dtype == np.uint8 and plans[1].future is None
    assert np.abs(plans[0].future_poses - plans[0].poses).max() < 1e-3
    assert "vae_dec" in plans[0].timing_ms
    plain = planner.plan(x["mosaics"].numpy(), x["ego_states"].numpy(), seeds)
    assert all(np.array_equal(a.poses, b.poses) for a, b in zip(plain, plans))  # imagining leaves the plan as it was


def test_png_frames_are_the_imagined_views_camera_by_camera(planner):
    cfg = planner.cfg
    frames = np.random.default_rng(0).integers(0, 256, (cfg.future_frames, cfg.view_height, cfg.mosaic_width, 3),
                                               dtype=np.uint8)
    pngs = imagine.png_frames(frames, cfg)
    assert list(pngs)[:2] == [f"{cfg.cameras[0]}_0", f"{cfg.cameras[0]}_1"] and len(pngs) == 6 * cfg.future_frames
    back = cv2.imdecode(np.frombuffer(pngs["rear_0"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    c = cfg.cameras.index("rear")
    np.testing.assert_array_equal(back, frames[0, :, c * cfg.view_width:(c + 1) * cfg.view_width])


def test_a_deploy_checkpoint_is_refused_naming_strip(deploy, capsys):
    with pytest.raises(ConfigError, match="strip"):
        Planner.from_checkpoint(deploy, imagine=True)
    with pytest.raises(ConfigError, match="strip"):
        imagine.require_video_branch(("action",), deploy)
    assert cli.main(["imagine", str(deploy), "--synthetic", "--out", str(deploy.parent / "out")]) == 1
    assert "strip" in capsys.readouterr().err


def test_the_cli_draws_the_real_future_above_the_imagined_one(ckpt, tmp_path, capsys):
    assert cli.main(["imagine", str(ckpt), "--demo-seed", "0", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "imagine.json").read_text())
    assert report["max_abs_pose_diff_m"] < 1e-3 and report["num_steps"] == 2 and report["scene"]["seed"] >= 4_000_000
    png = cv2.imread(str(tmp_path / "imagine.png"))
    assert png is not None and png.shape[0] > png.shape[1] / 4  # six frame pairs stacked
    assert (tmp_path / "imagine.gif").read_bytes()[:6] == b"GIF89a"


def test_quality_scores_put_a_perfect_future_above_a_noisy_one():
    rng = np.random.default_rng(0)
    real = rng.integers(0, 256, (3, 32, 128, 3), dtype=np.uint8)
    noisy = np.clip(real.astype(int) + rng.integers(-40, 40, real.shape), 0, 255).astype(np.uint8)
    same, worse = frame_scores(real, real, ("a", "b")), frame_scores(noisy, real, ("a", "b"))
    assert same["ssim"]["a"][0] == pytest.approx(1.0) and same["psnr"]["a"][0] > 90
    assert worse["psnr"]["b"][2] < same["psnr"]["b"][2] and worse["ssim"]["b"][2] < 1.0


def test_v1_imagine_is_off_by_default(served, images):
    with PlannerClient(served.url) as c, pytest.raises(PlannerError) as err:
        c.imagine(images, EGO, seed=1)
    assert err.value.status == 404 and "imagine" in err.value.message


def test_v1_imagine_answers_json_and_multipart_frames_and_explains(serve, images):
    s = serve(imagine=True)
    cfg = s.rt.planner.cfg
    with PlannerClient(s.url) as c:
        plan = c.plan(images, EGO, seed=3)
        r = c.imagine(images, EGO, seed=3, explain=True, timeout_ms=8000)
    assert r.trajectory == plan.trajectory and r.attention is not None and r.timing_ms.vae_dec > 0
    assert max(abs(a.x - b.x) for a, b in zip(r.trajectory, r.future_trajectory)) < 1e-3
    assert len(r.frames) == len(cfg.cameras) * cfg.future_frames
    view = cv2.imdecode(np.frombuffer(base64.b64decode(r.frames["front_0"]), np.uint8), cv2.IMREAD_COLOR)
    assert view.shape == (cfg.view_height, cfg.view_width, 3)
    files = [("request", ("r.json", json.dumps({"ego_states": EGO, "seed": 3}).encode(), "application/json"))]
    files += [(k, (f"{k}.jpg", v, "image/jpeg")) for k, v in images.items()]
    answer = httpx.post(s.url + "/v1/imagine", files=files, headers={"Accept": "multipart/form-data"}, timeout=30)
    assert answer.status_code == 200 and answer.headers["content-type"].startswith("multipart/form-data")
    boundary = answer.headers["content-type"].split("boundary=")[1]
    parts = answer.content.split(f"--{boundary}".encode())[1:-1]
    assert b'name="response"' in parts[0] and len(parts) == 1 + len(cfg.cameras) * cfg.future_frames
    fields = json.loads(parts[0].split(b"\r\n\r\n", 1)[1])
    assert fields["trajectory"] == plan.model_dump()["trajectory"] and "frames" not in fields
    png = parts[1].split(b"\r\n\r\n", 1)[1].removesuffix(b"\r\n")
    assert png.startswith(b"\x89PNG") and f'name="{cfg.cameras[0]}_0"'.encode() in parts[1]


def test_the_quality_report_scores_every_camera_and_future_frame_against_the_baseline(ckpt):
    r = evaluate(str(ckpt), scenes=1)
    cfg_cams = r["cameras"]
    for m in ("psnr", "ssim"):
        for side in ("imagined", "last_frame"):
            assert np.array(r["scores"][m][side]).shape == (len(cfg_cams), r["future_frames"])
    assert r["split"] == "test" and r["machine"] and r["dtype"] == "float32"
    assert "| camera | imagined | last frame |" in markdown(r)
