"""SV-WAM checkpoints: the directory format, a verifying memory-mapped loader, the video-branch strip, the demo.

The modules, in the order they build on each other:
    format   file names, `CheckpointError`, `TensorEntry`, `CheckpointInfo`, on-disk dtypes, the tensors a config
             and its branches imply (the format itself is described there and in docs/design.md#checkpoint-format)
    read     config.json, manifest.json and safetensors headers, verified without loading (`verify_checkpoint`)
    load     tensors (`read_state_dict`) or an eval-mode SVWAM (`load_checkpoint`), memory-mapped, strict
    write    `save_checkpoint`, `write_manifest`: checked first, written atomically, the same bytes every time
    strip    the deploy form without the video branch (`strip_checkpoint`), the branch's size (`branch_sizes`)
    demo     the seeded random checkpoint (`make_demo_checkpoint`) and the embedded default (`default_checkpoint_dir`)
    wan      official Wan2.2 weights (official or diffusers layout) into a checkpoint (`import_wan`)
Every public name of the first six is importable from `planner_service.checkpoint`; the Wan import lives in
`planner_service.checkpoint.wan`.

What it does not know: images, the sampler, the service; the serving dtype a device prefers (`planner.load_model`).
"""

from planner_service.checkpoint.demo import DEFAULT_DEMO_SEED, WEIGHTS_DIR, default_checkpoint_dir, make_demo_checkpoint
from planner_service.checkpoint.format import (
    BRANCHES, CONFIG_FILE, FORMAT_VERSION, INDEX_FILE, MANIFEST_FILE, SINGLE_FILE, CheckpointError, CheckpointInfo,
    TensorEntry, check_branches, check_tensors, disk_dtype, expected_tensors, is_video_key, parse_dtype, sha256_file)
from planner_service.checkpoint.load import load_checkpoint, read_state_dict
from planner_service.checkpoint.read import check_manifest, read_config, read_layout, verify_checkpoint
from planner_service.checkpoint.strip import StripReport, branch_sizes, strip_checkpoint
from planner_service.checkpoint.write import save_checkpoint, write_manifest

__all__ = [
    "BRANCHES", "CONFIG_FILE", "DEFAULT_DEMO_SEED", "FORMAT_VERSION", "INDEX_FILE", "MANIFEST_FILE", "SINGLE_FILE",
    "WEIGHTS_DIR", "CheckpointError", "CheckpointInfo", "StripReport", "TensorEntry", "branch_sizes",
    "check_branches", "check_manifest", "check_tensors", "default_checkpoint_dir", "disk_dtype", "expected_tensors",
    "is_video_key", "load_checkpoint", "make_demo_checkpoint", "parse_dtype", "read_config", "read_layout",
    "read_state_dict", "save_checkpoint", "sha256_file", "strip_checkpoint", "verify_checkpoint", "write_manifest",
]
