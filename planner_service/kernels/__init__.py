"""CPU kernels and fused forms for the plain-PyTorch model in `planner_service.model`, installed at load.

The model's modules are plain PyTorch with the official state-dict names, and that forward is the reference. This
package holds everything that makes it fast on the serving hardware, and hooks it in at explicit points only (the
class of a `dit.Linear`, attention, block or FFN, a `vae.CausalConv3d`; the `conv3d` and `impl` attributes of the
VAE's convs and norms), swapped in by one call, `install(model, mode=..., fuse=...)` (`install.py`):
- `build`: compiles and loads the hand-written AVX2 kernels (`cpu_kernels.c`); `cpu`: their ctypes calls;
- `linear`: few-row GEMMs (C kernel, oneDNN), oneDNN-packed bf16 weights, bf16 weights held for float32 compute,
  the FFN's fused GELU;
- `attention`: the few-query attention kernel and q/k/v as one GEMM; `block`: an action step's block in one C call;
- `vae`: the VAE's frame-wise convs, oneDNN conv + add, split taps and RMS_norm forms.
"""

from planner_service.kernels.install import Installation, Options, hold_bf16, install, installed, uninstall

__all__ = ["Installation", "Options", "hold_bf16", "install", "installed", "uninstall"]
