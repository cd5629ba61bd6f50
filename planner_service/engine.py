"""The engine: the only code that runs the deployed core generation (prefix pass + Euler action steps).

Set up once, index per call (gpt-fast's `setup_caches`): the engine allocates, for its whole life, the K/V
cache `PrefixCache` (layers, B_max, H, prefix_tokens + action_tokens, Dh) in the model's compute dtype and the
step buffers state (B_max, history, state_dim), z_ref (B_max, z_dim, ref_latent_frames, h, w) and noise
(B_max, action_tokens, action_dim). A call copies its B requests into the first rows of the buffers and runs
there; a batch above B_max runs in chunks of B_max. After warm-up a plan allocates no cache tensor.

Modes (`config.ENGINES`, the `PLANNER_ENGINE` setting, `--engine`):
- "eager": `model.encode_prefix` into the cache, then `sv_wam.euler` over `model.action_velocity`;
- "compile": the same two calls through `torch.compile(dynamic=False)`, the same loop. Each call runs at one
  of the engine's graph sizes (1, 2, 4, ... up to B_max): a batch is padded up to the next size (the padding
  rows hold whatever the buffers held; rows never mix), so warm-up compiles every shape that serving meets;
- "cuda-graph": prefix + all steps captured as one CUDA graph per graph size at warm-up, replayed on the
  static buffers. CUDA only; refused with a ConfigError elsewhere.
Kernels (`planner_service.kernels.install`, one step at construction, `mode` and `fuse` passed on): the engine
installs the CPU kernels and the load-time fusions into the model it is given, where they pay (benchmarks/core.py
--fusion-ab): for 16-bit weights q, k, v as one GEMM (float32 measured ~6% slower fused); for the eager engine on
CPU with bf16 weights every other block weight in oneDNN's blocked layout (12-row GEMMs no longer reorder their
weight at every call) and the FFN's tanh GELU in its fast form (inside its first GEMM with bf16 weights, the sigmoid
form in place with float32 ones); for the eager engine with float32 block weights that hold bf16 values, those
weights held in bf16 (half their memory and half the bytes a step reads, bitwise the same outputs); the other
engines get them back in float32 (their graphs would widen every weight).

The engine changes no model another engine prepared differently: a model already set up with the same options is
shared as it is; one set up with other options is refused (ConfigError). `release()` gives the model back: the
last engine to release it sets it back to the plain model (every change undone).

Explain (`generate_explained`, eager only: the compiled and captured units keep no per-layer rows to read): the
same prefix and the same Euler steps, each step's velocity also handing out every layer's action queries, from
which `planner_service.explain` computes the attention shares against the cache. The actions are `generate`'s,
bitwise; `generate` itself is untouched by it.

The abort check (`check(stage)`, raising to stop) is asked before the prefix and before every step; in
"cuda-graph" prefix and steps are one captured unit and it is asked once, before the unit ("prefix").

What it does not know: images, the VAE, normalization units, timing. Inputs are the model's tensors: state
normalized (B, history, state_dim), z_ref normalized latents, noise (B, action_tokens, action_dim) at t = 1;
the output is the normalized actions at t = 0, float32 (B, action_tokens, action_dim).
"""

from __future__ import annotations

import logging
from typing import Callable, Mapping, Sequence

import torch
from torch import Tensor

from planner_service import explain, kernels
from planner_service.config import ConfigError, PlannerConfig, engine_name
from planner_service.model.sv_wam import SVWAM, PrefixCache, euler

log = logging.getLogger(__name__)

Check = Callable[[str], None]


def seeded_noise(seeds: Sequence[int], shapes: Sequence[tuple[int, ...]], device="cpu") -> list[Tensor]:
    """Per-request noise: request i's tensors drawn in order from its own CPU `torch.Generator(seed_i)`, so a seed
    gives the same draws whatever batch it rides in. Returns one stacked (B, *shape) tensor per shape."""
    gens = [torch.Generator().manual_seed(int(s)) for s in seeds]
    draws = [[torch.randn(shape, generator=g) for shape in shapes] for g in gens]
    return [torch.stack([d[j] for d in draws]).to(device) for j in range(len(shapes))]


def action_noise(cfg: PlannerConfig, seeds: Sequence[int], device="cpu") -> Tensor:
    """(B, action_tokens, action_dim) noise at t = 1, one seeded generator per request."""
    return seeded_noise(seeds, [(cfg.action_tokens, cfg.action_dim)], device)[0]


def graph_sizes(max_batch_size: int) -> tuple[int, ...]:
    """Batch sizes the compiled and captured modes prepare: powers of two below B_max, and B_max."""
    sizes, b = {max_batch_size}, 1
    while b < max_batch_size:
        sizes.add(b)
        b *= 2
    return tuple(sorted(sizes))


class Engine:
    def __init__(self, model: SVWAM, max_batch_size: int = 1, mode: str = "eager", fuse: bool = True,
                 kernel_options: Mapping[str, bool] | None = None):
        """kernel_options: `kernels.Options` fields passed on to `kernels.install` (the benchmarks' A/B forms)."""
        self.mode = engine_name(mode)
        if max_batch_size < 1:
            raise ConfigError(f"max_batch_size must be at least 1, got {max_batch_size}")
        if mode == "cuda-graph" and model.device.type != "cuda":
            raise ConfigError(f"engine 'cuda-graph' needs a CUDA device; the model is on {model.device} "
                              "(use engine 'eager' or 'compile')")
        self.model = model
        self.cfg = model.cfg
        # refused where another engine set the model up otherwise
        self.kernels = kernels.install(model, mode=self.mode, fuse=fuse, **(kernel_options or {}))
        if model.prompt_keys < self.cfg.dit.text_len:
            log.info("the prompt's %d rows attend as %d keys (its zero padding merged into one)",
                     self.cfg.dit.text_len, model.prompt_keys)
        self.max_batch_size = max_batch_size
        self.schedule = self.cfg.schedule()
        self.sizes = (max_batch_size,) if mode == "eager" else graph_sizes(max_batch_size)
        self._compiled: tuple[Callable, Callable] | None = None
        if mode == "compile":
            self._compiled = (torch.compile(model.encode_prefix, dynamic=False),
                              torch.compile(model.action_velocity, dynamic=False))
        self._graphs: dict[int, tuple[torch.cuda.CUDAGraph, Tensor]] = {}
        self.groups = explain.key_groups(self.cfg, model.device)  # (prefix_tokens + action_tokens,) key -> group
        self.setup_caches()

    @property
    def explains(self) -> bool:
        """Whether `generate_explained` runs here: the eager engine only."""
        return self.mode == "eager"

    def release(self) -> None:
        """Give the model back: the last engine on it sets it back to the plain model (its kernels uninstalled)."""
        if self.kernels is not None:
            self.kernels.release()
            self.kernels = None

    # -- set up once ---------------------------------------------------------------------------------------
    def setup_caches(self) -> None:
        """Allocate the K/V cache and the step buffers for B_max requests (once; they live as long as the engine)."""
        cfg, dev, b = self.cfg, self.model.device, self.max_batch_size
        lh, lw = cfg.latent_hw
        self.cache = PrefixCache.allocate(cfg, b, self.model.compute_dtype, dev)
        self.state = torch.zeros(b, cfg.history, cfg.state_dim, device=dev)  # (B_max, T, 8) normalized
        self.z_ref = torch.zeros(b, cfg.vae.z_dim, cfg.ref_latent_frames, lh, lw, device=dev)  # (B_max, C, F, h, w)
        self.noise = torch.zeros(b, cfg.action_tokens, cfg.action_dim, device=dev)  # (B_max, A, 3) at t = 1
        self._graphs.clear()

    def cache_bytes(self) -> int:
        return 2 * self.cache.k.numel() * self.cache.k.element_size()

    @torch.inference_mode()
    def warm_up(self) -> None:
        """Compile (mode "compile") or capture (mode "cuda-graph") every graph size; run once (mode "eager")."""
        for size in self.sizes:
            self.generate(self.state[:size].clone(), self.z_ref[:size].clone(), self.noise[:size].clone())

    # -- the two callables and the one loop -------------------------------------------------------------------
    def prefix(self, state: Tensor, z_ref: Tensor, cache: PrefixCache) -> PrefixCache:
        fn = self._compiled[0] if self._compiled else self.model.encode_prefix
        return fn(state, z_ref, cache)

    def velocity(self, cache: PrefixCache, a: Tensor, t: float) -> Tensor:
        fn = self._compiled[1] if self._compiled else self.model.action_velocity
        return fn(cache, a, t)

    def _core(self, size: int, check: Check | None) -> Tensor:
        """Prefix + Euler steps on the first `size` rows of the buffers -> (size, A, 3) float32."""
        if check is not None:
            check("prefix")
        cache = self.prefix(self.state[:size], self.z_ref[:size], self.cache)
        step = None if check is None else (lambda: check("step"))
        return euler(lambda a, t: self.velocity(cache, a, t), self.noise[:size], self.schedule, before_step=step)

    # -- per call -------------------------------------------------------------------------------------------
    @torch.inference_mode()
    def prefix_velocity(self, state: Tensor, z_ref: Tensor, a_t: Tensor, t: float) -> Tensor:
        """The engine's prefix pass into its cache, then one action velocity at flow time t (the self-check's
        cached side; in mode "cuda-graph" the eager callables, the graph holding the whole unit)."""
        b = state.shape[0]
        self._load(state, z_ref, a_t)
        cache = self.prefix(self.state[:b], self.z_ref[:b], self.cache)
        return self.velocity(cache, self.noise[:b], t)

    @torch.inference_mode()
    def generate(self, state: Tensor, z_ref: Tensor, noise: Tensor, check: Check | None = None) -> Tensor:
        """Normalized actions at t = 0 (B, A, action_dim) float32 for B requests; chunks of B_max above it."""
        b = state.shape[0]
        if b > self.max_batch_size:
            m = self.max_batch_size
            return torch.cat([self.generate(state[i:i + m], z_ref[i:i + m], noise[i:i + m], check)
                              for i in range(0, b, m)])
        size = next(s for s in self.sizes if s >= b) if self.mode != "eager" else b
        self._load(state, z_ref, noise)
        if self.mode != "cuda-graph":
            return self._core(size, check)[:b]
        if check is not None:
            check("prefix")
        graph, out = self._graphs.get(size) or self._capture(size)
        graph.replay()
        return out[:b].clone()

    @torch.inference_mode()
    def generate_explained(self, state: Tensor, z_ref: Tensor, noise: Tensor, check: Check | None = None
                           ) -> tuple[Tensor, Tensor]:
        """`generate`'s actions (B, A, action_dim) and the action tokens' attention shares (B, steps, layers,
        groups) of every Euler step (`explain.key_groups`); eager engine only (ConfigError elsewhere)."""
        if not self.explains:
            raise ConfigError(f"explain runs on the eager engine; this one is {self.mode!r}")
        b, m = state.shape[0], self.max_batch_size
        if b > m:
            parts = [self.generate_explained(state[i:i + m], z_ref[i:i + m], noise[i:i + m], check)
                     for i in range(0, b, m)]
            return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
        self._load(state, z_ref, noise)
        if check is not None:
            check("prefix")
        cache = self.prefix(self.state[:b], self.z_ref[:b], self.cache)
        count, shares = explain.num_groups(self.cfg), []

        def velocity(a: Tensor, t: float) -> Tensor:
            queries: list[Tensor] = []
            v = self.model.action_velocity(cache, a, t, queries)
            shares.append(explain.layer_shares(queries, cache, self.groups, count))  # (B, layers, groups)
            return v

        step = None if check is None else (lambda: check("step"))
        actions = euler(velocity, self.noise[:b], self.schedule, before_step=step)
        return actions, torch.stack(shares, dim=1)

    def _load(self, state: Tensor, z_ref: Tensor, noise: Tensor) -> None:
        b = state.shape[0]
        self.state[:b].copy_(state, non_blocking=True)
        self.z_ref[:b].copy_(z_ref, non_blocking=True)
        self.noise[:b].copy_(noise, non_blocking=True)

    def _capture(self, size: int) -> tuple[torch.cuda.CUDAGraph, Tensor]:
        """Capture prefix + steps for `size` rows as one CUDA graph (warm-up runs on a side stream first)."""
        log.info("capturing the core generation for batch %d as a CUDA graph", size)
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(2):
                self._core(size, None)
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            out = self._core(size, None)
        self._graphs[size] = (graph, out)
        return graph, out
