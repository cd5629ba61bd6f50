"""The seeded demo checkpoint (`make_demo_checkpoint`) and the embedded default (`default_checkpoint_dir`).

What it does not know: training (`planner_service.demo` makes the trained embedded weights), serving.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from pathlib import Path

import torch

from planner_service.checkpoint.format import BRANCHES, MANIFEST_FILE, CheckpointError, CheckpointInfo
from planner_service.checkpoint.write import save_checkpoint
from planner_service.config import preset as preset_config
from planner_service.model.seeded import seeded_model

log = logging.getLogger(__name__)

DEFAULT_DEMO_SEED = 0
WEIGHTS_DIR = Path(__file__).resolve().parents[2] / "weights"


def make_demo_checkpoint(out: str | os.PathLike, preset: str = "demo", seed: int = 0,
                         shard_bytes: int | None = None, dtype: str | torch.dtype | None = None,
                         prompt_tokens: int | None = None) -> CheckpointInfo:
    """A seeded random checkpoint of a preset holding both branches; honestly `trained: false`.
    The same arguments always give the same bytes, hence the same sha256. prompt_tokens: the prompt's first rows
    kept and the rest zero, as Wan pads a prompt to text_len (an imported checkpoint's form: its padding attends
    as one key, `dit.distinct_rows`); by default every row is drawn, the most keys a cross-attention reads."""
    cfg = preset_config(preset)
    text_len = cfg.dit.text_len
    if prompt_tokens is not None and not 1 <= prompt_tokens <= text_len:
        raise CheckpointError(f"prompt_tokens {prompt_tokens}: the prompt has 1 to {text_len} tokens (text_len)")
    model = seeded_model(cfg, seed, branches=BRANCHES, inference=False)  # float32 as drawn; save_checkpoint casts
    name = f"sv-wam-{preset}-random-seed{seed}"
    if prompt_tokens is not None and prompt_tokens < text_len:
        model.pad_prompt(prompt_tokens)
        name += f"-prompt{prompt_tokens}"
    return save_checkpoint(model, cfg, out, BRANCHES, trained=False, shard_bytes=shard_bytes, dtype=dtype,
                           name=name, version="1")


def default_checkpoint_dir(root: str | os.PathLike | None = None) -> Path:
    """The embedded default checkpoint, `weights/demo`: the demo preset trained in the demo world
    (`planner-service train-demo`, then strip to bf16), committed with its manifest and loaded verified like any
    other, `trained: true`.

    Where `root/demo` holds no checkpoint (an empty `root`, as in tests, or a checkout without the weights), the
    demo preset with seeded random weights (seed `DEFAULT_DEMO_SEED`, `trained: false`) is made there on first
    use (a few seconds) into a temp directory and renamed into place, so a half-written checkpoint is never seen
    and concurrent first uses agree. `make_demo_checkpoint` / `planner-service make-demo` make that random one
    anywhere."""
    root = Path(root) if root is not None else WEIGHTS_DIR
    path = root / "demo"
    if not (path / MANIFEST_FILE).exists():
        log.info("no checkpoint at %s: creating the untrained (random, seed %d) demo checkpoint there", path,
                 DEFAULT_DEMO_SEED)
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".demo.build-", dir=root))
        try:
            make_demo_checkpoint(tmp / "demo", "demo", seed=DEFAULT_DEMO_SEED)
            try:
                os.rename(tmp / "demo", path)
            except OSError:
                if not (path / MANIFEST_FILE).exists():
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return path
