"""A demo training run's checkpoint re-written for distribution: how the embedded default `weights/demo` is made.

`export_checkpoint` reads a run's checkpoint (verified, every tensor as stored), writes it in the chosen dtype
(the tensors `sv_wam.keep_fp32` names stay float32) with the chosen branches, its name, version and training config
kept. What it does not know: training, the service (which strips the video branch at load).
"""

from __future__ import annotations

from pathlib import Path

from planner_service.checkpoint import read_config, read_state_dict, save_checkpoint


def export_checkpoint(src: str | Path, dst: str | Path, dtype: str = "bfloat16",
                      branches: tuple[str, ...] = ("action", "video")) -> Path:
    """A trained checkpoint re-written in `dtype` (keep_fp32 tensors stay float32) with `branches` and its training
    config: how the embedded default `weights/demo` is made from a run's last checkpoint (both branches, so the
    joint masked form can be checked and training continued; the service strips the video branch at load)."""
    info_cfg = read_config(src)
    sd, info = read_state_dict(src, branches, "cpu", dtype=None, verify=True)
    save_checkpoint(sd, info.config, dst, branches, trained=info.trained, dtype=dtype, name=info.name,
                    version=info.version, training=info_cfg.get("training"))
    return Path(dst)


def training_start(src: str | Path, dst: str | Path, seed: int = 0) -> tuple[Path, Path]:
    """A deploy checkpoint (action branch only) as a training run's start: dst/init, a float32 two-branch
    checkpoint (its action branch widened exactly, the seeded video branch of `seed`), and dst/vae.pt, its VAE with
    the latent statistics it was trained on (`autoencoder.save`), so `train-demo --vae dst/vae.pt --init dst/init`
    encodes new data with the served encoder and continues from the served weights."""
    from planner_service.demo import autoencoder
    from planner_service.demo.video_branch import two_branch_model

    dst = Path(dst)
    model, _, cfg = two_branch_model(src, seed)
    raw = read_config(src)
    save_checkpoint(model.state_dict(), cfg, dst / "init", ("action", "video"), trained=bool(raw.get("trained")),
                    name=raw.get("name"), version=str(raw.get("version", "1")), training=raw.get("training"))
    autoencoder.save(model.vae, list(cfg.vae.latents_mean), list(cfg.vae.latents_std), dst / "vae.pt",
                     history=[{"from": str(src)}])
    return dst / "init", dst / "vae.pt"
