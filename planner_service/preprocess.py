"""Camera bytes to model input: decode, resize, crop, mosaic, and the reference clip the VAE encodes.

Per view (`decode_view`): JPEG or PNG bytes are decoded with OpenCV, resized to cover
(cfg.resize_width, cfg.resize_height) with the aspect ratio kept, and center-cropped to
(cfg.view_width, cfg.view_height). A 16:9 frame is therefore resized exactly to the resize size; any other
aspect ratio is scaled until both sides cover it, and the crop cuts the excess symmetrically. Views go side by
side in `cfg.cameras` order (`mosaic`), one mosaic per history frame, frame 0 the oldest (`decode_frames`).
`reference_clip` turns the uint8 mosaics into the VAE's [-1, 1] float clip [f0, f0, f1, ..., f_{T-1}].

Fast path (`fast=True`): a JPEG whose 1/2, 1/4 or 1/8 scale still covers the resize target is decoded at the
smallest such scale (libjpeg's DCT-domain scaling, `cv2.IMREAD_REDUCED_COLOR_*`), which skips most of the
inverse DCT, upsampling and colour-conversion work; then the same resize and crop. It differs from the full
decode + resize by about 1 in 8-bit units on average (benchmarks/preprocess.py measures it). Decoding runs in
threads: OpenCV releases the GIL, so the images of a request decode in parallel.

Conventions: output is uint8 RGB, (H, W, 3) per view, (history, H, len(cameras) * W, 3) per request.
Grayscale input is replicated to three channels, an alpha channel is dropped (camera frames are opaque),
16-bit PNG is rounded to 8 bit (v / 257, not truncated), EXIF orientation is ignored (cameras are mounted,
frames are used as stored). An image smaller than the resize size is refused, never upscaled; so is one
over MAX_PIXELS before it is decoded (decompression bombs), and so is anything that is not JPEG or PNG.
Every refusal is an `InputError` naming the camera and frame.

What it does not know: the model, devices other than the one `reference_clip` is asked for, HTTP.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Mapping, Sequence
from concurrent.futures import Executor, ThreadPoolExecutor

import cv2
import numpy as np
import torch

from planner_service.config import PlannerConfig

MAX_PIXELS = 8192 * 8192  # decoded-size cap, checked from the header before any pixel is decoded

_JPEG_SOI = b"\xff\xd8"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Start-of-frame markers that carry the image size (C4 DHT, C8 JPG and CC DAC are not frames).
_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})
_REDUCED = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2))


class InputError(ValueError):
    """A client image or image set the planner refuses. `code` is machine-readable; camera/frame say where."""

    def __init__(self, code: str, message: str, camera: str | None = None, frame: int | None = None):
        self.code, self.camera, self.frame = code, camera, frame
        where = ", ".join(p for p in (camera and f"camera {camera!r}", frame is not None and f"frame {frame}") if p)
        super().__init__(f"{where}: {message}" if where else message)


# -- one view ------------------------------------------------------------------------------------------------

def _jpeg_size(data: bytes) -> tuple[int, int, int] | None:
    """(width, height, start of scan) read from the marker segments, or None if they are broken."""
    i, n, size = 2, len(data), None
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if length < 2:
            return None
        if marker in _JPEG_SOF and i + 9 <= n:
            size = int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
        if marker == 0xDA:
            return (*size, i) if size else None
        i += 2 + length
    return None


def _header(data: bytes, camera: str | None, frame: int | None) -> tuple[str, int, int]:
    """(format, width, height) from the header alone; refuses what can not or must not be decoded."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InputError("bad_image_type", f"image must be bytes, got {type(data).__name__}", camera, frame)
    data = bytes(data) if isinstance(data, memoryview) else data
    if len(data) == 0:
        raise InputError("empty_image", "image is empty (0 bytes)", camera, frame)
    if data.startswith(_JPEG_SOI):
        parsed = _jpeg_size(data)
        if parsed is None:
            raise InputError("undecodable", "JPEG header is broken (no frame size before the scan)", camera, frame)
        w, h, scan = parsed
        if data.find(b"\xff\xd9", scan) < 0:
            raise InputError("undecodable", "JPEG is truncated (no end-of-image marker)", camera, frame)
        fmt = "jpeg"
    elif data.startswith(_PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise InputError("undecodable", "PNG header is broken (no IHDR chunk)", camera, frame)
        w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        fmt = "png"
    else:
        raise InputError("unsupported_format", f"image is neither JPEG nor PNG (starts {data[:4].hex()})",
                         camera, frame)
    if w * h > MAX_PIXELS:
        raise InputError("image_too_large", f"image is {w}x{h}, over the {MAX_PIXELS}-pixel limit", camera, frame)
    if w == 0 or h == 0:
        raise InputError("undecodable", f"image header says {w}x{h}", camera, frame)
    return fmt, w, h


def _cover_size(w: int, h: int, cfg: PlannerConfig) -> tuple[int, int]:
    """Smallest aspect-preserving size covering the resize size (exactly the resize size for its own aspect)."""
    s = max(cfg.resize_width / w, cfg.resize_height / h)
    return max(cfg.resize_width, round(w * s)), max(cfg.resize_height, round(h * s))


def _to_bgr8(img: np.ndarray, camera: str | None, frame: int | None) -> np.ndarray:
    """Any decoded image -> uint8 (H, W, 3) BGR: 16 bit rounded (v / 257), gray replicated, alpha dropped."""
    if img.dtype == np.uint16:
        img = ((img.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise InputError("undecodable", f"unsupported sample type {img.dtype}", camera, frame)
    channels = 1 if img.ndim == 2 else img.shape[2]
    if channels == 1:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if channels == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if channels != 3:
        raise InputError("undecodable", f"unsupported channel count {channels}", camera, frame)
    return img


def _decode_bgr(data: bytes, cfg: PlannerConfig, camera: str | None, frame: int | None, fast: bool) -> np.ndarray:
    """Decode, resize to cover, center-crop: uint8 (view_h, view_w, 3) BGR (a view into the resized image)."""
    fmt, w, h = _header(data, camera, frame)
    if w < cfg.resize_width or h < cfg.resize_height:
        raise InputError("image_too_small", f"image is {w}x{h}, smaller than the "
                         f"{cfg.resize_width}x{cfg.resize_height} resize size", camera, frame)
    nw, nh = _cover_size(w, h, cfg)
    flags = cv2.IMREAD_UNCHANGED  # PNG: keep 16 bit and alpha so they are converted on purpose, not by accident
    if fmt == "jpeg":
        flags = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
        if fast:  # the smallest DCT-domain scale that still covers the target (libjpeg rounds sizes up)
            flags = next((f | cv2.IMREAD_IGNORE_ORIENTATION for d, f in _REDUCED
                          if -(-w // d) >= nw and -(-h // d) >= nh), flags)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise InputError("undecodable", f"{fmt.upper()} data could not be decoded", camera, frame)
    img = _to_bgr8(img, camera, frame)
    # Shrinking by more than 2x needs area averaging against aliasing; up to 2x, bilinear still reads every
    # source pixel and is ~5x faster (after a reduced decode the remaining shrink is under 2x below 16x images).
    shrink = img.shape[1] / nw
    interp = cv2.INTER_AREA if shrink > 2 else cv2.INTER_LINEAR
    if img.shape[:2] != (nh, nw):
        img = cv2.resize(img, (nw, nh), interpolation=interp)
    y0, x0 = (nh - cfg.view_height) // 2, (nw - cfg.view_width) // 2
    return img[y0:y0 + cfg.view_height, x0:x0 + cfg.view_width]


def decode_view(data: bytes, cfg: PlannerConfig, camera: str | None = None, frame: int | None = None,
                fast: bool = True) -> np.ndarray:
    """One camera image -> uint8 (view_height, view_width, 3) RGB. camera/frame only name it in errors."""
    return cv2.cvtColor(_decode_bgr(data, cfg, camera, frame, fast), cv2.COLOR_BGR2RGB)


# -- a request's images --------------------------------------------------------------------------------------

_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def default_pool() -> ThreadPoolExecutor:
    """The shared decode pool, made on first use: one thread per core (at most 16)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=min(16, os.cpu_count() or 1), thread_name_prefix="decode")
        return _POOL


def _decode_into(jobs: list[tuple[bytes, str, int | None, np.ndarray]], cfg: PlannerConfig, fast: bool,
                 pool: Executor | None) -> None:
    """Decode each job's bytes into its output slice, in parallel; the first error in job order is raised."""
    def one(job):
        data, camera, frame, out = job
        out[...] = cv2.cvtColor(_decode_bgr(data, cfg, camera, frame, fast), cv2.COLOR_BGR2RGB)  # ~15x a numpy flip

    futures = [(pool or default_pool()).submit(one, job) for job in jobs]
    try:
        for f in futures:
            f.result()
    except BaseException:
        for f in futures:
            f.cancel()
        raise


def _view_slice(out: np.ndarray, i: int, cfg: PlannerConfig) -> np.ndarray:
    return out[:, i * cfg.view_width:(i + 1) * cfg.view_width]  # (view_h, view_w, 3) of the mosaic


def decode_camera_set(images: Mapping[str, bytes], cfg: PlannerConfig, frame: int | None = None,
                      fast: bool = True, pool: Executor | None = None) -> np.ndarray:
    """One time step, keyed by camera name (exactly cfg.cameras) -> uint8 mosaic (view_h, mosaic_width, 3)."""
    for name in images:
        if name not in cfg.cameras:
            raise InputError("unknown_image", f"unknown camera {name!r}; cameras are {list(cfg.cameras)}",
                             frame=frame)
    for camera in cfg.cameras:
        if camera not in images:
            raise InputError("missing_image", f"image missing: {len(images)} of {len(cfg.cameras)} cameras "
                             f"sent, expected {list(cfg.cameras)}", camera, frame)
    out = np.empty((cfg.view_height, cfg.mosaic_width, 3), np.uint8)  # (H, cameras * W, 3)
    jobs = [(images[c], c, frame, _view_slice(out, i, cfg)) for i, c in enumerate(cfg.cameras)]
    _decode_into(jobs, cfg, fast, pool)
    return out


def decode_frames(images: Mapping[str, bytes], cfg: PlannerConfig, fast: bool = True,
                  pool: Executor | None = None) -> np.ndarray:
    """All history frames, keyed "{camera}_{t}" (t = 0 oldest .. history-1 current), exactly that key set
    -> uint8 mosaics (history, view_h, mosaic_width, 3)."""
    expected = {f"{c}_{t}": (c, t) for t in range(cfg.history) for c in cfg.cameras}
    for key in images:
        if key not in expected:
            camera, _, t = str(key).rpartition("_")
            known = camera in cfg.cameras and t.isdigit()  # e.g. "front_7": a real camera, a frame out of range
            raise InputError("unknown_image", f"unknown image key {key!r}; keys are '{{camera}}_{{t}}' with camera "
                             f"in {list(cfg.cameras)} and t in 0..{cfg.history - 1}",
                             camera if known else None, int(t) if known else None)
    missing = [ct for key, ct in expected.items() if key not in images]
    if missing:
        camera, t = missing[0]
        raise InputError("missing_image", f"image {camera}_{t} missing: {len(images)} of {len(expected)} images "
                         f"sent ({len(missing)} missing)", camera, t)
    out = np.empty((cfg.history, cfg.view_height, cfg.mosaic_width, 3), np.uint8)  # (T, H, cameras * W, 3)
    jobs = [(images[f"{c}_{t}"], c, t, _view_slice(out[t], i, cfg))
            for t in range(cfg.history) for i, c in enumerate(cfg.cameras)]
    _decode_into(jobs, cfg, fast, pool)
    return out


def mosaic(views: Sequence[np.ndarray]) -> np.ndarray:
    """Views (each uint8 (H, W, 3), in camera order) side by side -> uint8 (H, len(views) * W, 3)."""
    if not views:
        raise ValueError("mosaic needs at least one view")
    shape = views[0].shape
    for i, v in enumerate(views):
        if v.dtype != np.uint8 or v.ndim != 3 or v.shape[2] != 3 or v.shape != shape:
            raise ValueError(f"view {i} is {v.dtype} {v.shape}; every view must be uint8 {shape[:2]} x 3")
    return np.concatenate(views, axis=1)


# -- the VAE's reference clip --------------------------------------------------------------------------------

def reference_clip(mosaics: np.ndarray | torch.Tensor, device: torch.device | str | None = None) -> torch.Tensor:
    """uint8 mosaics (..., T, H, W, 3), oldest first -> float32 (..., 3, 1 + T, H, W) in [-1, 1] on `device`.

    The clip is [f0, f0, f1, ..., f_{T-1}]: the VAE's causal first chunk is a single frame, so repeating the
    oldest frame makes 1 + T frames (1 + 4k for T = 4k). The uint8 moves to the device first (4x fewer bytes
    than float), then one strided copy converts and transposes and one in-place pass scales: 0 -> -1, 255 -> 1.
    """
    x = torch.from_numpy(np.ascontiguousarray(mosaics)) if isinstance(mosaics, np.ndarray) else mosaics
    if x.dtype != torch.uint8 or x.ndim < 4 or x.shape[-1] != 3:
        raise ValueError(f"mosaics must be uint8 (..., T, H, W, 3), got {x.dtype} {tuple(x.shape)}")
    x = x.to(device) if device is not None else x
    *lead, t, h, w, _ = x.shape
    clip = torch.empty((*lead, 3, 1 + t, h, w), dtype=torch.float32, device=x.device)  # (..., 3, 1+T, H, W)
    clip[..., 1:, :, :].copy_(x.movedim(-1, -4))  # (..., T, H, W, 3) -> (..., 3, T, H, W), uint8 -> float
    clip[..., 0, :, :].copy_(clip[..., 1, :, :])
    return clip.div_(127.5).sub_(1.0)
