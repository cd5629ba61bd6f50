"""SV-WAM: the Wan2.2 DiT and VAE plus state/action tokenizers and an action head, with the action-centered mask.

Token sequence (docs/design.md#tokens-and-the-action-centered-mask):
    training / joint   Y = [S (history), V_ref (ref_tokens), A_t (action_tokens), V_fut_t (fut_tokens)]
    deployed           Y = [S, V_ref, A_t]
Mask: S and V_ref attend to S + V_ref only; A attends to S + V_ref + A; V_fut attends to everything. So the prefix
S + V_ref never depends on the flow time or on A, and the deployed path runs it once per request at t = 0, keeps
every layer's self-attention K/V (after RMSNorm and RoPE) in a `PrefixCache`, and then each Euler step runs only
the action tokens against that cache.

Conventions:
- flow time t in [0, 1], t = 1 is pure noise, t = 0 clean; the DiT sees 1000 t. Prefix tokens always get t = 0.
- Euler: A <- A + (t_next - t) v(A, t) over `cfg.schedule()` (t = 1, ..., 0), a constant Python list. `euler` is
  the project's one sampler loop: the reference `sample_actions`, the engine (`planner_service.engine`), the
  joint paths of the benchmark and the tests all run it.
- positions: V_ref on Wan's 3D grid at f = 0 .. ref_latent_frames-1, V_fut continuing at the following frames;
  S and A get position (0, 0, 0), i.e. no rotation; their order comes from learned `pos` vectors.
- actions and states here are normalized (geometry.py owns units); inputs of the model are tensors only.

What it does not know: images, JPEGs, SE(2), devices beyond "the device of my parameters", how the engine
compiles or captures the prefix and the step (it only passes them a preallocated `PrefixCache`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Callable, Sequence, TypeVar

import torch
from torch import Tensor, nn

from planner_service.config import EQUIVALENCE_TOLERANCE, WAN_TIME_SCALE, ConfigError, PlannerConfig, preset, require
from planner_service.model.dit import LayerNorm, Linear, WanDiT, distinct_rows, grid_positions, rope_tables
from planner_service.model.vae import WanVAE

VIDEO_BRANCH_PREFIXES = ("dit.head.", "vae.decoder.", "vae.conv2.")
MASK_FORMS = ("ranges", "tensor", "none")  # joint forward: key ranges (fast), explicit mask tensor, no mask
X = TypeVar("X", Tensor, tuple)


def euler(velocity: Callable[[X, float], X], x: X, schedule: Sequence[float],
          before_step: Callable[[], None] | None = None) -> X:
    """The sampler loop: x <- x + (t_next - t) velocity(x, t) over consecutive flow times of `schedule` (a
    constant list from t = 1, noise, to t = 0, clean). x is a tensor, or a tuple of tensors denoised together
    (actions and future latents) with velocity returning a tuple alike. `before_step()` runs before each step
    (the planner's abort check); nothing else happens between steps, so the loop can be compiled or captured."""
    for t, t_next in zip(schedule[:-1], schedule[1:]):
        if before_step is not None:
            before_step()
        v = velocity(x, t)
        x = tuple(xi + (t_next - t) * vi for xi, vi in zip(x, v)) if isinstance(x, tuple) else x + (t_next - t) * v
    return x


def keep_fp32(key: str) -> bool:
    """Parameters that stay float32 in a bf16 deployment, as in the official model: time embedding and
    projection, modulations, norms, heads, and the small SV-WAM additions. Everything else takes the dtype."""
    if key.startswith("sv."):
        return True
    if key.startswith("dit."):
        k = key[len("dit."):]
        return (k.startswith(("time_embedding.", "time_projection.", "head."))
                or "modulation" in k or ".norm" in k)
    return False


HELD_KEY = re.compile(r"dit\.blocks\.\d+\.(self_attn\.[qkvo]|cross_attn\.[qkvo]|ffn\.[02])\.weight")


def held_key(key: str) -> bool:
    """The weights `kernels.hold_bf16` holds in bf16 for a float32 model (every block Linear's): a loader keeps them
    as the checkpoint stores them."""
    return HELD_KEY.fullmatch(key) is not None


class TokenEmbedder(nn.Module):
    """Linear(in, D) - SiLU - Linear(D, D) per token, plus a learned position vector per slot."""

    def __init__(self, in_dim: int, dim: int, num_tokens: int):
        super().__init__()
        self.mlp = nn.Sequential(Linear(in_dim, dim), nn.SiLU(), Linear(dim, dim))
        self.pos = nn.Parameter(torch.zeros(num_tokens, dim))

    def forward(self, x: Tensor) -> Tensor:
        # `dit.Linear`: with the kernels installed a few float32 tokens take the step's few-row GEMM on CPU
        return self.mlp(x.float()) + self.pos  # (B, N, in) -> (B, N, D)


class ActionHead(nn.Module):
    """Like Wan's video head: modulated non-affine LN (modulation + the action token's time embedding) + Linear."""

    def __init__(self, dim: int, action_dim: int, eps: float):
        super().__init__()
        self.norm = LayerNorm(dim, eps=eps, elementwise_affine=False)
        self.modulation = nn.Parameter(torch.zeros(1, 2, dim))
        self.head = nn.Linear(dim, action_dim)

    def forward(self, x: Tensor, e: Tensor) -> Tensor:
        shift, scale = (self.modulation + e.unsqueeze(2)).unbind(2)  # e (B, 1, D) -> (B, 1, D) each
        return self.head(torch.addcmul(shift, self.norm(x), 1 + scale))  # (B, A, action_dim)


class SVAdditions(nn.Module):
    """The `sv.*` namespace: tokenizers, action head and the fixed prompt's text-encoder output."""

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        d = cfg.dit.dim
        self.state_embedder = TokenEmbedder(cfg.state_dim, d, cfg.history)
        self.action_embedder = TokenEmbedder(cfg.action_dim, d, cfg.action_tokens)
        self.action_head = ActionHead(d, cfg.action_dim, cfg.dit.eps)
        # The fixed prompt, already encoded (zero-padded to text_len rows as Wan does); no text encoder at serve time.
        self.register_buffer("prompt_context", torch.zeros(cfg.dit.text_len, cfg.dit.text_dim))


@dataclass
class PrefixCache:
    """Self-attention K/V of the prefix for every layer, with room for the action tokens after it.

    k, v: (layers, B, H, prefix_len + action_tokens, Dh). Rows [0, prefix_len) hold the prefix and never change;
    rows [prefix_len, end) are rewritten by every action step. The engine allocates one for its largest batch
    once (`allocate`) and plans smaller batches in its leading rows (`view`), so serving allocates no cache.
    """

    k: Tensor
    v: Tensor
    prefix_len: int

    @classmethod
    def allocate(cls, cfg: PlannerConfig, batch: int, dtype: torch.dtype, device) -> "PrefixCache":
        d = cfg.dit
        shape = (d.num_layers, batch, d.num_heads, cfg.prefix_tokens + cfg.action_tokens, d.head_dim)
        return cls(torch.zeros(shape, dtype=dtype, device=device), torch.zeros(shape, dtype=dtype, device=device),
                   cfg.prefix_tokens)

    @property
    def batch(self) -> int:
        return self.k.shape[1]

    def view(self, batch: int) -> "PrefixCache":
        """The first `batch` requests' rows (a view: same storage)."""
        require(batch <= self.batch, f"batch {batch} exceeds the cache's {self.batch} rows")
        return PrefixCache(self.k[:, :batch], self.v[:, :batch], self.prefix_len)

    def layer(self, i: int, start: int) -> tuple[Tensor, Tensor, int]:
        """(k_buf, v_buf, start) of layer i as `dit.SelfAttention.attend` takes it: (B, H, T, Dh) each."""
        return self.k[i], self.v[i], start


class SVWAM(nn.Module):
    def __init__(self, cfg: PlannerConfig, branches: tuple[str, ...] = ("action", "video")):
        super().__init__()
        require("action" in branches and set(branches) <= {"action", "video"},
                f"branches must be ('action',) or ('action', 'video'), got {branches}")
        self.cfg = cfg
        self.branches = tuple(branches)
        video = "video" in branches
        self.dit = WanDiT(cfg.dit, video_head=video)
        self.vae = WanVAE(cfg.vae, decoder=video)
        self.sv = SVAdditions(cfg)
        self._prepared: dict | None = None

    @property
    def device(self) -> torch.device:
        return self.sv.action_embedder.pos.device

    @property
    def compute_dtype(self) -> torch.dtype:
        return self.dit.blocks[0].self_attn.compute_dtype

    # -- set up once --------------------------------------------------------------------------------
    @torch.no_grad()
    def prepare(self, merge_prompt: bool = True) -> "SVWAM":
        """Build what every request only reads: text K/V (of the prompt's distinct rows, each weighted by its count:
        the zero padding attends as one key, `dit.distinct_rows`; merge_prompt=False keeps every row, for A/Bs),
        time embeddings at t = 0 and the schedule's t, RoPE tables and masks for the token layout. Call after loading
        weights or moving the model."""
        cfg, dev = self.cfg, self.device
        ctx = self.sv.prompt_context[None]  # (1, text_len, text_dim)
        rope = rope_tables(cfg.dit, self.token_positions()).to(dev)  # (L_joint, Dh/2), order [S, V_ref, A, V_fut]
        rows, log_count = distinct_rows(ctx[0]) if merge_prompt else (ctx[0], None)
        self._prepared = {"text_kv": self.dit.text_kv(rows[None], log_count), "rope": rope, "time": {},
                          "merge_prompt": merge_prompt}
        for t in [0.0, *cfg.schedule()[:-1]]:
            self._time(t)
        return self

    @torch.no_grad()
    def pad_prompt(self, tokens: int) -> "SVWAM":
        """Keep the prompt's first `tokens` rows and zero the rest, as Wan pads a prompt to text_len (an imported
        checkpoint's form; seeded weights draw every row). Call prepare() after."""
        self.sv.prompt_context[tokens:] = 0
        return self

    def reprepare(self) -> None:
        """prepare() again as it was last called, where it was (after kernels changed how the model computes)."""
        if self._prepared is not None:
            self.prepare(self._prepared["merge_prompt"])

    @property
    def prompt_keys(self) -> int:
        """How many keys each cross-attention reads: text_len, or the prompt's distinct rows where merged."""
        return self._state()["text_kv"][0].k.shape[2]

    def _state(self) -> dict:
        if self._prepared is None:
            raise RuntimeError("call model.prepare() after loading the weights")
        return self._prepared

    def _time(self, t: float | Tensor) -> tuple[Tensor, Tensor]:
        """(e (B|1, 1, D), e0 (B|1, 1, 6, D)) for flow time t: a float is looked up (and cached once);
        a tensor (B,) of per-request times is computed."""
        if isinstance(t, Tensor):
            e, e0 = self.dit.embed_time(WAN_TIME_SCALE * t.to(self.device, torch.float32))
            return e[:, None], e0[:, None]
        cache = self._state()["time"]
        if t not in cache:
            e, e0 = self.dit.embed_time(torch.tensor([WAN_TIME_SCALE * t], device=self.device))
            cache[t] = (e[:, None], e0[:, None])
        return cache[t]

    def _rope(self, start: int, end: int) -> Tensor:
        return self._state()["rope"][start:end]

    def token_positions(self, draws: int = 1, with_video: bool = True) -> Tensor:
        """(L, 3) integer RoPE positions (f, h, w) of [S, V_ref, A x draws (, V_fut)]: V_ref on Wan's 3D grid from
        frame 0, V_fut on the frames after it, S and A at (0, 0, 0), i.e. no rotation."""
        cfg = self.cfg
        fr, (th, tw) = cfg.ref_latent_frames, cfg.token_hw
        zeros = lambda n: torch.zeros(n, 3, dtype=torch.long)  # noqa: E731  S and A: no rotation
        parts = [zeros(cfg.history), grid_positions(fr, th, tw), zeros(draws * cfg.action_tokens)]
        if with_video:
            parts.append(grid_positions(cfg.fut_latent_frames, th, tw, first_frame=fr))
        return torch.cat(parts)

    # -- embeddings: prefix and suffix ----------------------------------------------------------------
    def embed_prefix(self, state: Tensor, z_ref: Tensor) -> Tensor:
        """state (B, history, state_dim) normalized, z_ref (B, C, ref_latent_frames, h, w) -> (B, L_prefix, D)."""
        cfg = self.cfg
        require(tuple(state.shape[1:]) == (cfg.history, cfg.state_dim),
                f"state must be (B, {cfg.history}, {cfg.state_dim}), got {tuple(state.shape)}")
        s = self.sv.state_embedder(state.to(self.device))  # (B, history, D)
        v, grid = self.dit.patchify(z_ref.to(self.device))  # (B, ref_tokens, D)
        require(grid == (cfg.ref_latent_frames, *cfg.token_hw), f"z_ref token grid {grid} does not match the config")
        return torch.cat([s, v], dim=1)

    def embed_suffix(self, a_t: Tensor) -> Tensor:
        require(tuple(a_t.shape[1:]) == (self.cfg.action_tokens, self.cfg.action_dim),
                f"actions must be (B, {self.cfg.action_tokens}, {self.cfg.action_dim}), got {tuple(a_t.shape)}")
        return self.sv.action_embedder(a_t.to(self.device))  # (B, A, D)

    # -- deployed path: prefix once, then action-only steps against the cache ---------------------------
    @torch.no_grad()
    def encode_prefix(self, state: Tensor, z_ref: Tensor, cache: PrefixCache | None = None) -> PrefixCache:
        """Prefix pass at t = 0: every layer's self-attention K/V of [S, V_ref] written into `cache` (the
        engine's preallocated one, B rows or more) or into a fresh one (the reference path); returns the cache
        view of this batch's rows."""
        st = self._state()
        x = self.embed_prefix(state, z_ref)  # (B, Lp, D)
        b, lp, _ = x.shape
        if cache is None:
            cache = PrefixCache.allocate(self.cfg, b, self.compute_dtype, self.device)
        cache = cache.view(b)
        require(cache.prefix_len == lp, f"cache holds a {cache.prefix_len}-token prefix, the input {lp}")
        _, e0 = self._time(0.0)
        rope = self._rope(0, lp)
        last = len(self.dit.blocks) - 1
        for i, (block, kv) in enumerate(zip(self.dit.blocks, st["text_kv"])):
            x = block(x, e0, rope, kv, cache=cache.layer(i, 0), kv_only=i == last)
        return cache

    @torch.no_grad()
    def action_velocity(self, cache: PrefixCache, a_t: Tensor, t: float | Tensor,
                        queries: list[Tensor] | None = None) -> Tensor:
        """Action velocity (B, A, action_dim) for noisy normalized actions a_t at flow time t, prefix from cache.
        With a list `queries`, each layer's action queries (B, H, A, Dh) are appended to it (`action_queries`, for
        `planner_service.explain`); the velocity is the same either way."""
        st = self._state()
        e, e0 = self._time(t)
        x = self.embed_suffix(a_t)  # (B, A, D); no rotation for action tokens
        for i, (block, kv) in enumerate(zip(self.dit.blocks, st["text_kv"])):
            if queries is not None:
                queries.append(action_queries(block, x, e0))
            x = block(x, e0, None, kv, cache=cache.layer(i, cache.prefix_len))
        return self.sv.action_head(x, e)

    @torch.no_grad()
    def sample_actions(self, state: Tensor, z_ref: Tensor, noise: Tensor) -> Tensor:
        """The reference sampler: prefix into a fresh cache, then `euler` from noise (B, A, action_dim) at t = 1
        to normalized actions at t = 0. The engine runs the same two calls on its preallocated cache."""
        cache = self.encode_prefix(state, z_ref)
        return euler(lambda a, t: self.action_velocity(cache, a, t), noise.to(self.device, torch.float32),
                     self.cfg.schedule())

    # -- reference forms: uncached action-only, and the joint training form -----------------------------
    def layout(self, with_video: bool) -> dict[str, slice]:
        """Slices of the token sequence [S, V_ref, A (, V_fut)]."""
        cfg = self.cfg
        lp = cfg.prefix_tokens
        out = {"state": slice(0, cfg.history), "ref": slice(cfg.history, lp),
               "action": slice(lp, lp + cfg.action_tokens)}
        if with_video:
            out["future"] = slice(lp + cfg.action_tokens, lp + cfg.action_tokens + cfg.fut_tokens)
        return out

    def attention_mask(self, with_video: bool, draws: int = 1) -> Tensor:
        """Action-centered mask (L, L) bool, True = query row may attend key column, over [S, V_ref, A (, V_fut)];
        with several `draws` over [S, V_ref, A^0 .. A^(draws-1) (, V_fut)] (`training_velocity`): each draw sees
        the prefix and itself, V_fut sees the prefix, A^0 and itself."""
        cfg = self.cfg
        lp, n_a = cfg.prefix_tokens, cfg.action_tokens
        end = lp + draws * n_a
        n = end + (cfg.fut_tokens if with_video else 0)
        mask = torch.zeros(n, n, dtype=torch.bool)
        mask[:, :lp] = True  # every token sees the prefix; the prefix sees only itself
        for d in range(draws):
            act = slice(lp + d * n_a, lp + (d + 1) * n_a)
            mask[act, act] = True  # a draw sees itself, never another draw or the future video
        mask[end:, lp:lp + n_a] = True  # the future video sees A^0 ...
        mask[end:, end:] = True  # ... and itself
        return mask.to(self.device)

    def key_ends(self, with_video: bool) -> tuple[tuple[int, int], ...]:
        """The action-centered mask as block-causal key ranges: each query block sees a prefix of the keys."""
        ends = [self.cfg.prefix_tokens, self.cfg.prefix_tokens + self.cfg.action_tokens]
        if with_video:
            ends.append(ends[-1] + self.cfg.fut_tokens)
        return tuple((e, e) for e in ends)

    @torch.no_grad()
    def joint_velocity(self, state: Tensor, z_ref: Tensor, a_t: Tensor, z_fut: Tensor | None, t: float,
                       mask: str = "ranges") -> tuple[Tensor, Tensor | None]:
        """One forward over [S, V_ref, A_t (, V_fut_t)] at flow time t -> (action velocity, video velocity or None).

        z_fut (B, C, fut_latent_frames, h, w) noisy future latents, or None for the uncached action-only form.
        mask="ranges" applies the action-centered mask as block-causal key ranges (unmasked kernels, fast);
        "tensor" applies the explicit (L, L) mask tensor (the reference form); "none" runs full attention (the
        "w/o mask" variant, where every token sees every token).
        """
        if mask not in MASK_FORMS:
            raise ConfigError(f"mask must be one of {MASK_FORMS}, got {mask!r}")
        st = self._state()
        with_video = z_fut is not None
        lay = self.layout(with_video)
        parts = [self.embed_prefix(state, z_ref), self.embed_suffix(a_t)]
        if with_video:
            require(self.dit.head is not None, "the joint form needs the video branch")
            v_fut, grid = self.dit.patchify(z_fut.to(self.device))
            require(grid == (self.cfg.fut_latent_frames, *self.cfg.token_hw),
                    f"z_fut token grid {grid} does not match the config")
            parts.append(v_fut)
        x = torch.cat(parts, dim=1)  # (B, L, D)
        b, n, _ = x.shape
        lp = lay["ref"].stop
        # Per-token modulation: t = 0 for the prefix, t for actions and future video.
        (e_0, e0_0), (e_t, e0_t) = self._time(0.0), self._time(t)
        is_prefix = (torch.arange(n, device=self.device) < lp)[None, :, None]  # (1, L, 1)
        e = torch.where(is_prefix, e_0, e_t)  # (1, L, D)
        e0 = torch.where(is_prefix[..., None], e0_0, e0_t)  # (1, L, 6, D)
        mask_tensor = self.attention_mask(with_video) if mask == "tensor" else None
        key_ends = self.key_ends(with_video) if mask == "ranges" else None
        rope = self._rope(0, n)
        for block, kv in zip(self.dit.blocks, st["text_kv"]):
            x = block(x, e0, rope, kv, mask=mask_tensor, key_ends=key_ends)
        v_a = self.sv.action_head(x[:, lay["action"]], e_t)
        if not with_video:
            return v_a, None
        out = self.dit.head(x[:, lay["future"]], e[:, lay["future"]])
        return v_a, self.dit.unpatchify(out, grid)

    # -- training form: the joint sequence with gradients, several action draws per prefix ---------------
    def training_velocity(self, state: Tensor, z_ref: Tensor, a_t: Tensor, t: Tensor, z_fut: Tensor | None = None,
                          mask: str = "ranges") -> tuple[Tensor, Tensor | None]:
        """The joint forward with gradients (training): [S, V_ref, A^0 .. A^(K-1) (, V_fut_t)] through the blocks.

        state (B, history, state_dim) normalized, z_ref (B, C, ref_latent_frames, h, w), a_t (B, K, A, action_dim)
        K noisy action draws, t (B, K) their flow times, z_fut (B, C, fut_latent_frames, h, w) noisy at t[:, 0] or
        None -> (action velocities (B, K, A, action_dim), video velocity (B, C, fut_latent_frames, h, w) or None).
        Draw 0 is the joint sequence's A (the one V_fut attends to); each further draw sees S + V_ref and itself
        only (`attention_mask(draws=K)`), which under the mask is the action part of another joint sequence with the
        same prefix: K noise/t draws for the price of one prefix, whose K/V every draw reads without a copy.
        Unlike `joint_velocity` it reads nothing `prepare()` built: text K/V (every prompt row), time embeddings and
        RoPE are computed here, with gradients through the text and time embeddings. A model as built (no kernels
        installed: those are inference forms). mask="ranges": block-causal key ranges where they express the mask
        (one draw), else the mask tensor; "tensor": the mask tensor always.
        """
        require(mask in ("ranges", "tensor"), f"mask must be 'ranges' or 'tensor', got {mask!r}")
        cfg, dit = self.cfg, self.dit
        b, k, n_a, _ = a_t.shape
        require(tuple(t.shape) == (b, k), f"t must be (B, K) = {(b, k)}, got {tuple(t.shape)}")
        with_video = z_fut is not None
        lp = cfg.prefix_tokens
        _, e0_0 = dit.embed_time(torch.zeros(1, device=self.device))  # (1, 6, D): the prefix at t = 0
        e_t, e0_t = dit.embed_time(WAN_TIME_SCALE * t.reshape(-1).to(self.device, torch.float32))  # (B*K, [6,] D)
        six = e0_t.shape[1:]  # (6, D)
        parts = [self.embed_prefix(state, z_ref), self.embed_suffix(a_t.reshape(b * k, n_a, -1)).view(b, k * n_a, -1)]
        e0 = [e0_0.expand(b, lp, *six), e0_t[:, None].expand(-1, n_a, -1, -1).reshape(b, k * n_a, *six)]
        if with_video:
            require(dit.head is not None, "the joint form needs the video branch")
            v_fut, grid = dit.patchify(z_fut.to(self.device))  # (B, Lf, D)
            require(grid == (cfg.fut_latent_frames, *cfg.token_hw),
                    f"z_fut token grid {grid} does not match the config")
            parts.append(v_fut)
            e0.append(e0_t.view(b, k, *six)[:, :1].expand(-1, v_fut.shape[1], -1, -1))  # draw 0's time
        x = torch.cat(parts, dim=1)  # (B, L, D)
        e0 = torch.cat(e0, dim=1)  # (B, L, 6, D) per token: t = 0 for the prefix, each draw's t, draw 0's for V_fut
        rope = rope_tables(cfg.dit, self.token_positions(k, with_video)).to(self.device)
        if mask == "ranges" and k == 1:
            attend = {"key_ends": self.key_ends(with_video)}
        else:
            attend = {"mask": self.attention_mask(with_video, draws=k)}
        text_kv = dit.text_kv(self.sv.prompt_context[None])  # every row, with gradients through the text embedding
        for block, kv in zip(dit.blocks, text_kv):
            x = block(x, e0, rope, kv, **attend)
        acts = slice(lp, lp + k * n_a)
        v_a = self.sv.action_head(x[:, acts].reshape(b * k, n_a, -1), e_t[:, None]).view(b, k, n_a, -1)
        if not with_video:
            return v_a, None
        out = dit.head(x[:, acts.stop:], e_t.view(b, k, -1)[:, :1])  # draw 0's time embedding (B, 1, D)
        return v_a, dit.unpatchify(out, grid)


def action_queries(block: nn.Module, x: Tensor, e0: Tensor) -> Tensor:
    """The self-attention queries (B, H, A, Dh) a block computes for action rows x (B, A, D) at time projection e0,
    as `dit.Block.forward` computes them (no rotation: action tokens sit at position (0, 0, 0)). Computed apart
    from the block's own forward, which may run as one kernel call that keeps its queries to itself."""
    shift, scale = (block.modulation + e0).unbind(2)[:2]  # (B, A|1, D) each
    h = torch.addcmul(shift, block.norm1(x), 1 + scale)
    attn = block.self_attn
    return attn.heads(attn.norm_q(attn.q(h))).to(attn.compute_dtype).transpose(1, 2)


@torch.no_grad()
def init_weights(model: nn.Module, seed: int = 0, std_scale: float = 1.0) -> nn.Module:
    """Seeded random weights at a scale that keeps activations O(1): fan-in scaled matrices, small non-zero
    biases and modulations, norm gains near 1, position vectors O(1). Materializes meta tensors on CPU."""
    if any(p.is_meta for p in model.parameters()) or any(b.is_meta for b in model.buffers()):
        model.to_empty(device="cpu")
    g = torch.Generator().manual_seed(seed)
    for name, p in sorted(model.named_parameters()):
        leaf = name.rsplit(".", 1)[-1]
        if "modulation" in name:
            vals = torch.randn(p.shape, generator=g) * 0.2
        elif leaf == "pos":
            vals = torch.randn(p.shape, generator=g) * 0.5
        elif leaf in ("gamma",) or (leaf == "weight" and p.ndim == 1):
            vals = 1 + 0.1 * torch.randn(p.shape, generator=g)
        elif leaf == "bias":
            vals = 0.02 * torch.randn(p.shape, generator=g)
        else:
            fan_in = p[0].numel() if p.ndim > 1 else p.numel()
            vals = torch.randn(p.shape, generator=g) * (std_scale / fan_in**0.5)
        p.copy_(vals)
    for name, b in model.named_buffers():
        if name.endswith("prompt_context"):
            b.copy_(torch.randn(b.shape, generator=g))
    if isinstance(model, SVWAM):
        model._prepared = None
    return model


def cast_for_inference(model: SVWAM, dtype: torch.dtype) -> SVWAM:
    """Cast parameters to dtype except the ones `keep_fp32` names (fp32 modulation/residual, as official); bf16
    weights held for float32 compute (`kernels.hold_bf16`) take it too. Cast before installing kernels
    (`kernels.install`): a fused q/k/v matrix is not recast."""
    for name, p in model.named_parameters():
        if p.is_floating_point():
            p.data = p.data.to(torch.float32 if keep_fp32(name) else dtype)
    model._prepared = None
    return model


@torch.no_grad()
def check_equivalence(preset_name: str = "tiny", seed: int = 0, t: float = 0.8333333333333334) -> dict:
    """Prove on random fp32 weights that the cached path, the uncached action-only forward and the masked joint
    forward give the same action velocities, and that dropping the mask does not (so a broken mask shows)."""
    cfg = preset(preset_name).replace(dtype="float32")
    with torch.device("meta"):
        model = SVWAM(cfg)
    init_weights(model, seed).eval().prepare()
    inputs = cfg.dummy_inputs(batch=2, seed=seed)
    state, z_ref, a_t, z_fut = inputs["state"], inputs["z_ref"], inputs["a_t"], inputs["z_fut"]
    v_joint, _ = model.joint_velocity(state, z_ref, a_t, z_fut, t, mask="tensor")
    v_action_only, _ = model.joint_velocity(state, z_ref, a_t, None, t, mask="tensor")
    v_cached = model.action_velocity(model.encode_prefix(state, z_ref), a_t, t)
    v_unmasked, _ = model.joint_velocity(state, z_ref, a_t, z_fut, t, mask="none")
    diff = lambda a, b: float((a - b).abs().max())  # noqa: E731
    report = {
        "preset": preset_name,
        "max_abs_diff_cached_vs_joint": diff(v_cached, v_joint),
        "max_abs_diff_action_only_vs_joint": diff(v_action_only, v_joint),
        "max_abs_diff_unmasked_vs_joint": diff(v_unmasked, v_joint),
        "tolerance": EQUIVALENCE_TOLERANCE,
    }
    worst = max(report["max_abs_diff_cached_vs_joint"], report["max_abs_diff_action_only_vs_joint"])
    report["ok"] = worst <= EQUIVALENCE_TOLERANCE
    return report

