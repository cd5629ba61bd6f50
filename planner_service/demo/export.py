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
