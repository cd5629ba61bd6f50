"""Configs for the planner and its two networks, the named presets, a lossless JSON round trip, and the
project's one vocabulary.

The vocabulary (names every other module reads from here, never retypes): dtype names (`DTYPE_NAMES`; the
short spellings bf16/fp16/fp32 are accepted at the edges by `dtype_name`, one spelling inside), the planner's
stage names (`STAGES`), engine modes (`ENGINES`), CLI command names (`COMMANDS`), the Wan time scale
(`WAN_TIME_SCALE`: the DiT's timestep input is 1000 t) and the tolerances (`EQUIVALENCE_TOLERANCE` for the
float32 proof that the cached path equals the masked joint forward, `SELF_CHECK_TOLERANCE` and
`self_check_tolerance()` for the start-up check). Invalid configuration raises `ConfigError` (a ValueError),
never an assert, so validation holds under `python -O` too.

One frozen dataclass per network (`DiTConfig`, `VAEConfig`) and one for the whole planner (`PlannerConfig`),
which owns the camera layout, image sizes, token counts, normalization constants and the flow schedule.
`DiTConfig` uses the field names of the official Wan2.2 `config.json`, so that file maps onto it directly.
Every size is a config value: nothing in the package assumes 3072 channels or 30 layers.

Derived sizes (token grid, latent frames, mosaic width) are properties, never stored, so a config read back
from JSON can not disagree with itself.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

CAMERAS = ("front_left", "front", "front_right", "rear_right", "rear", "rear_left")

# Wan2.2 VAE per-channel latent statistics (reference/wan22.md section 2.5), channel order 0..47.
WAN22_LATENTS_MEAN = (
    -0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557, -0.1382, 0.0542, 0.2813, 0.0891,
    0.1570, -0.0098, 0.0375, -0.1825, -0.2246, -0.1207, -0.0698, 0.5109, 0.2665, -0.2108, -0.2158, 0.2502,
    -0.2055, -0.0322, 0.1109, 0.1567, -0.0729, 0.0899, -0.2799, -0.1230, -0.0313, -0.1649, 0.0117, 0.0723,
    -0.2839, -0.2083, -0.0520, 0.3748, 0.0152, 0.1957, 0.1433, -0.2944, 0.3573, -0.0548, -0.1681, -0.0667,
)
WAN22_LATENTS_STD = (
    0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.4990, 0.4818, 0.5013, 0.8158, 1.0344, 0.5894, 1.0901,
    0.6885, 0.6165, 0.8454, 0.4978, 0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146, 0.8986, 0.5659,
    0.7069, 0.5338, 0.4889, 0.4917, 0.4069, 0.4999, 0.6866, 0.4093, 0.5709, 0.6065, 0.6415, 0.4944,
    0.5726, 1.2042, 0.5458, 1.6887, 0.3971, 1.0600, 0.3943, 0.5537, 0.5444, 0.4089, 0.7468, 0.7744,
)

# -- the vocabulary ------------------------------------------------------------------------------------

DTYPE_NAMES = ("float32", "bfloat16", "float16")  # the one internal spelling (torch's)
DTYPE_ALIASES = {"fp32": "float32", "bf16": "bfloat16", "fp16": "float16"}  # accepted at the edges
# The planner's stages (docs/design.md#stage-vocabulary); "total" is their sum.
STAGES = ("vis_enc", "core_gen", "other")
ABORT_POINTS = ("vis_enc", "prefix", "step")  # where Planner.plan asks abort(stage)
ENGINES = ("eager", "compile", "cuda-graph")  # how the engine runs core generation
COMMANDS = ("serve", "plan", "strip", "import-wan", "make-demo", "inspect", "verify", "bench", "check-equivalence",
            "train-demo", "fit-video-branch", "eval-demo", "drive", "replay", "make-demo-log", "imagine")
WAN_TIME_SCALE = 1000.0  # flow time t in [0, 1] -> the DiT's timestep input WAN_TIME_SCALE * t
EQUIVALENCE_TOLERANCE = 1e-5  # float32 max abs diff: cached path == action-only == masked joint forward
SELF_CHECK_TOLERANCE = 1e-4  # start-up self-check, relative, float32 weights
HALF_PRECISION_FACTOR = 100  # ... times this for 16-bit weights


class ConfigError(ValueError):
    """A configuration, setting or input shape that the planner can not run with; the message names it."""


def dtype_name(dtype) -> str:
    """The one spelling of a dtype, torch's: a torch.dtype's own name (any dtype: "bfloat16", "int64"); a string
    must name a serving dtype in either spelling ("bf16" or "bfloat16" -> "bfloat16"), else ConfigError."""
    name = str(dtype).removeprefix("torch.")
    if not isinstance(dtype, str):  # a torch.dtype (config.py does not import torch)
        return name
    name = DTYPE_ALIASES.get(name, name)
    if name not in DTYPE_NAMES:
        raise ConfigError(f"unknown dtype {name!r}; use one of {list(DTYPE_NAMES)} (or {list(DTYPE_ALIASES)})")
    return name


def torch_dtype(name):
    """torch.dtype for a dtype name of either spelling (or a torch.dtype, returned as it is)."""
    import torch

    if isinstance(name, torch.dtype):
        return name
    return getattr(torch, dtype_name(name))


def self_check_tolerance(dtype, base: float = SELF_CHECK_TOLERANCE) -> float:
    """Relative tolerance of the start-up self-check for weights of `dtype`: base for float32, base x 100 for
    16-bit weights (their rounding, not a broken cache, sets the floor)."""
    return base * (1 if dtype_name(dtype) == "float32" else HALF_PRECISION_FACTOR)


def require(ok: bool, message: str) -> None:
    """Raise ConfigError(message) unless ok: the explicit check that replaces validation asserts."""
    if not ok:
        raise ConfigError(message)


def engine_name(name: str) -> str:
    if name not in ENGINES:
        raise ConfigError(f"unknown engine {name!r}; use one of {list(ENGINES)}")
    return name



@dataclass(frozen=True)
class DiTConfig:
    """Wan2.2 DiT. Field names follow the official config.json; defaults are TI2V-5B."""

    dim: int = 3072
    ffn_dim: int = 14336
    freq_dim: int = 256
    in_dim: int = 48
    out_dim: int = 48
    num_heads: int = 24
    num_layers: int = 30
    text_len: int = 512
    text_dim: int = 4096
    eps: float = 1e-6
    patch_size: tuple[int, int, int] = (1, 2, 2)
    rope_theta: float = 10000.0
    rope_max_positions: int = 1024

    def __post_init__(self):
        require(self.dim % self.num_heads == 0, f"DiT dim {self.dim} must split evenly into {self.num_heads} heads")
        require(self.head_dim % 2 == 0, f"RoPE needs an even head_dim, got {self.head_dim}")

    @property
    def head_dim(self) -> int:
        return self.dim // self.num_heads

    @property
    def rope_axis_dims(self) -> tuple[int, int, int]:
        """Real dims per RoPE axis (frame, row, column): 44/42/42 for head_dim 128 (wan22.md 7.2)."""
        d = self.head_dim
        return (d - 4 * (d // 6), 2 * (d // 6), 2 * (d // 6))

    @classmethod
    def from_official(cls, cfg: dict[str, Any]) -> "DiTConfig":
        """Map an official Wan2.2 config.json onto this config; keys it does not know are ignored.

        The official class never reads patch_size/text_dim/qk_norm from config.json (ignore_for_config),
        so those keep their TI2V defaults here too.
        """
        names = {"dim", "ffn_dim", "freq_dim", "in_dim", "out_dim", "num_heads", "num_layers", "text_len", "eps"}
        return cls(**{k: cfg[k] for k in names if k in cfg})


@dataclass(frozen=True)
class VAEConfig:
    """Wan2.2 VAE (4x16x16 compression). Defaults are the TI2V-5B VAE."""

    dim: int = 160
    dec_dim: int = 256
    z_dim: int = 48
    dim_mult: tuple[int, ...] = (1, 2, 4, 4)
    num_res_blocks: int = 2
    temporal_downsample: tuple[bool, ...] = (False, True, True)
    latents_mean: tuple[float, ...] = WAN22_LATENTS_MEAN
    latents_std: tuple[float, ...] = WAN22_LATENTS_STD

    def __post_init__(self):
        require(len(self.latents_mean) == self.z_dim == len(self.latents_std),
                f"VAE needs one latent mean/std per channel: z_dim {self.z_dim}, {len(self.latents_mean)} means, "
                f"{len(self.latents_std)} stds")
        require(len(self.temporal_downsample) == len(self.dim_mult) - 1,
                f"VAE temporal_downsample needs {len(self.dim_mult) - 1} entries (one per down stage)")

    @property
    def spatial_stride(self) -> int:
        return 2 * 2 ** (len(self.dim_mult) - 1)  # 2x2 patchify, then x2 per down stage

    @property
    def temporal_stride(self) -> int:
        return 2 ** sum(self.temporal_downsample)


@dataclass(frozen=True)
class PlannerConfig:
    """The whole SV-WAM planner: cameras, image sizes, tokens, normalization, schedule, precision."""

    name: str
    dit: DiTConfig = field(default_factory=DiTConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    cameras: tuple[str, ...] = CAMERAS
    # Each view: resize to cover (resize_width, resize_height), then center-crop (view_width, view_height).
    view_width: int = 448
    view_height: int = 224
    resize_width: int = 455
    resize_height: int = 256
    history: int = 4  # past frames per camera, oldest first; the last is the current frame
    state_dim: int = 8  # [c1..c4 one-hot command, vx, vy, ax, ay]
    action_dim: int = 3  # (dx, dy, dpsi) per action step, ego-relative
    action_tokens: int = 12
    action_dt: float = 0.5  # seconds per action token
    navsim_poses: int = 8  # the first 8 poses form the NAVSIM 4 s trajectory
    future_frames: int = 12  # future RGB frames the video branch predicts during training
    state_min: tuple[float, float, float, float] = (-2.0, -0.5, -5.1, -5.4)
    state_max: tuple[float, float, float, float] = (20.4, 0.5, 3.6, 5.6)
    action_min: tuple[float, float, float] = (0.0, -0.5, -math.radians(8.0))
    action_max: tuple[float, float, float] = (8.0, 0.5, math.radians(8.0))
    flow_shift: float = 5.0
    num_steps: int = 2
    dtype: str = "float32"

    def __post_init__(self):
        stride = self.vae.spatial_stride * self.dit.patch_size[1]
        require(self.view_height % stride == 0 and self.view_width % stride == 0,
                f"view size {self.view_width}x{self.view_height} must be a multiple of {stride} "
                "(VAE stride x DiT patch)")
        require(self.resize_width >= self.view_width and self.resize_height >= self.view_height,
                "the resize must cover the view crop")
        require(self.history % self.vae.temporal_stride == 0,
                f"history {self.history} must be a multiple of {self.vae.temporal_stride}: the reference clip "
                "has 1 + 4k frames")
        require(self.future_frames % self.vae.temporal_stride == 0,
                f"future_frames must be a multiple of {self.vae.temporal_stride}")
        require(self.vae.z_dim == self.dit.in_dim == self.dit.out_dim,
                "VAE z_dim, DiT in_dim and out_dim must be equal")
        require(self.state_dim == 4 + len(self.state_min) and len(self.state_min) == len(self.state_max),
                "state_dim must be 4 command values + one min/max per continuous state")
        require(self.dtype in DTYPE_NAMES, f"dtype must be one of {list(DTYPE_NAMES)}, got {self.dtype!r}")
        require(len(set(self.cameras)) == len(self.cameras), "camera names must be unique")
        require(self.num_steps >= 1, "num_steps must be at least 1")

    # -- derived sizes ----------------------------------------------------------------------------
    @property
    def mosaic_width(self) -> int:
        return self.view_width * len(self.cameras)

    @property
    def clip_frames(self) -> int:
        """Reference clip [f0, f0, f1, ..., f_{T-1}]: the oldest frame repeated once, 1 + history frames."""
        return 1 + self.history

    @property
    def ref_latent_frames(self) -> int:
        return 1 + self.history // self.vae.temporal_stride

    @property
    def fut_latent_frames(self) -> int:
        return self.future_frames // self.vae.temporal_stride

    @property
    def latent_hw(self) -> tuple[int, int]:
        s = self.vae.spatial_stride
        return self.view_height // s, self.mosaic_width // s

    @property
    def token_hw(self) -> tuple[int, int]:
        lh, lw = self.latent_hw
        return lh // self.dit.patch_size[1], lw // self.dit.patch_size[2]

    @property
    def ref_tokens(self) -> int:
        th, tw = self.token_hw
        return self.ref_latent_frames * th * tw

    @property
    def fut_tokens(self) -> int:
        th, tw = self.token_hw
        return self.fut_latent_frames * th * tw

    @property
    def prefix_tokens(self) -> int:
        return self.history + self.ref_tokens

    def schedule(self, num_steps: int | None = None) -> list[float]:
        """Shifted flow times t_0 = 1 (noise) > ... > t_N = 0 (clean): t = a u / (1 + (a - 1) u), u = 1 - i/N, with
        a = flow_shift and N = num_steps (None: the config's; another N for step-count ablations)."""
        a, n = self.flow_shift, self.num_steps if num_steps is None else num_steps
        return [a * u / (1 + (a - 1) * u) for u in (1 - i / n for i in range(n + 1))]

    def dummy_inputs(self, batch: int = 1, seed: int = 0, device="cpu") -> dict[str, Any]:
        """Random inputs of this config's shapes, for tests, warm-up and benchmarks:
        model level: state (B, history, state_dim) normalized, z_ref / z_fut (B, z_dim, frames, h, w) latents,
        a_t (B, action_tokens, action_dim) noisy normalized actions; planner level: mosaics uint8
        (B, history, view_height, mosaic_width, 3) and raw ego_states (B, history, state_dim) in physical units."""
        import torch

        g = torch.Generator().manual_seed(seed)
        lh, lw = self.latent_hw
        z, b, n = self.vae.z_dim, batch, self.history
        command = torch.nn.functional.one_hot(torch.randint(0, 4, (b, n), generator=g), 4).float()
        state = torch.cat([command, torch.rand(b, n, self.state_dim - 4, generator=g) * 2 - 1], dim=-1)
        lo, hi = torch.tensor(self.state_min), torch.tensor(self.state_max)
        raw = torch.cat([command, lo + (hi - lo) * torch.rand(b, n, self.state_dim - 4, generator=g)], dim=-1)
        out = {
            "state": state,
            "z_ref": torch.randn(b, z, self.ref_latent_frames, lh, lw, generator=g),
            "a_t": torch.randn(b, self.action_tokens, self.action_dim, generator=g),
            "z_fut": torch.randn(b, z, self.fut_latent_frames, lh, lw, generator=g),
            "ego_states": raw,
            "mosaics": torch.randint(0, 256, (b, n, self.view_height, self.mosaic_width, 3), generator=g,
                                     dtype=torch.uint8),
        }
        return {k: v.to(device) for k, v in out.items()}

    # -- JSON round trip ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PlannerConfig":
        d = dict(d)
        dit = DiTConfig(**_tuples(DiTConfig, d.pop("dit")))
        vae = VAEConfig(**_tuples(VAEConfig, d.pop("vae")))
        return cls(dit=dit, vae=vae, **_tuples(cls, d))

    @classmethod
    def from_json(cls, s: str) -> "PlannerConfig":
        return cls.from_dict(json.loads(s))

    def replace(self, **changes) -> "PlannerConfig":
        return dataclasses.replace(self, **changes)


def _tuples(cls, d: dict[str, Any]) -> dict[str, Any]:
    """JSON has no tuples: turn lists back into tuples for tuple-typed fields; refuse unknown fields."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def _small_vae(dim: int, dec_dim: int) -> VAEConfig:
    return VAEConfig(dim=dim, dec_dim=dec_dim)


PRESETS: dict[str, PlannerConfig] = {
    # The exact official Wan2.2-TI2V-5B DiT and VAE.
    "wan2.2-ti2v-5b": PlannerConfig(name="wan2.2-ti2v-5b", dtype="bfloat16"),
    # A few hundred million DiT parameters at the real view sizes: CPU benchmarks at a meaningful size.
    "small": PlannerConfig(
        name="small",
        dit=DiTConfig(dim=1024, ffn_dim=4096, num_heads=8, num_layers=16),
        vae=_small_vae(dim=32, dec_dim=64),
    ),
    # The embedded default: real 448x224 views and the real pipeline, small enough that one plan takes
    # about 220 ms on a 2-core CPU in bf16 (AMX); one residual block per VAE stage keeps the full-resolution
    # encoder stages cheap.
    "demo": PlannerConfig(
        name="demo",
        dit=DiTConfig(dim=256, ffn_dim=1024, num_heads=4, num_layers=4, text_len=64, text_dim=256),
        vae=VAEConfig(dim=8, dec_dim=16, num_res_blocks=1),
        dtype="bfloat16",
    ),
    # Seconds-fast tests: small views (6 x 64x32 -> 24 video tokens per latent frame).
    "tiny": PlannerConfig(
        name="tiny",
        dit=DiTConfig(dim=64, ffn_dim=128, num_heads=2, num_layers=2, text_len=16, text_dim=32),
        vae=_small_vae(dim=8, dec_dim=8),
        view_width=64,
        view_height=32,
        resize_width=65,
        resize_height=37,
    ),
}


def preset(name: str) -> PlannerConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; known: {sorted(PRESETS)}") from None
