"""Camera bytes to model input: decode, resize, crop, mosaic, and the reference clip the VAE encodes.

Per view (`decode_view`): JPEG bytes are decoded with libjpeg-turbo through simplejpeg in strict mode (a
corrupt entropy-coded segment, which libjpeg reports only as a warning and OpenCV hides by patching the
blocks, is refused as `undecodable`), PNG bytes with OpenCV; the view is resized to cover
(cfg.resize_width, cfg.resize_height) with the aspect ratio kept, and center-cropped to
(cfg.view_width, cfg.view_height). A 16:9 frame is therefore resized exactly to the resize size; any other
aspect ratio is scaled until both sides cover it, and the crop cuts the excess symmetrically. Views go side by
side in `cfg.cameras` order (`mosaic`), one mosaic per history frame, frame 0 the oldest (`decode_frames`).
`reference_clip` turns the uint8 mosaics into the VAE's [-1, 1] float clip [f0, f0, f1, ..., f_{T-1}].

Fast path (`fast=True`): a JPEG whose 1/2, 1/4 or 1/8 scale still covers the resize target is decoded at the
smallest such scale (libjpeg's DCT-domain scaling, the same 1/2, 1/4, 1/8 factors OpenCV's
`IMREAD_REDUCED_COLOR_*` use, bit for bit), which skips most of the inverse DCT, upsampling and colour-conversion
work; then the same resize and crop. It differs from the full
decode + resize by about 1 in 8-bit units on average (benchmarks/preprocess.py measures it). Decoding runs in
threads: both decoders release the GIL, so the images of a request decode in parallel.

Before any decoder runs (`image_headers.read_header`): the file must be on the whitelist of what the decoders
were fuzzed on (8-bit Huffman JPEG with 1 or 3 components, PNG), its marker or chunk walk is bounded, a PNG's
image data is inflated with a bounded output (exactly what its header needs, nothing after), and the memory the
decode takes (output, coefficient buffers, conversion copies, the resized image) is held against a per-image
and a per-request limit (`DecodeLimits`), so a 400 KB 16-bit 8192x8192 PNG is refused in microseconds instead of
taking gigabytes. `DecodePool` bounds the backlog of the decode threads (a request's images are admitted
together, or wait for room while still wanted) and the decode memory of the images decoding at once, and
`stop()` is asked while waiting and before each image, so the decode work of a request nobody waits for ends
after the images already running.

Conventions: output is uint8 RGB, (H, W, 3) per view, (history, H, len(cameras) * W, 3) per request.
Grayscale input is replicated to three channels, an alpha channel is dropped (camera frames are opaque),
16-bit PNG is rounded to 8 bit (v / 257, not truncated), EXIF orientation is ignored (cameras are mounted,
frames are used as stored). An image smaller than the resize size is refused, never upscaled; so is one
over MAX_PIXELS or over its decoded-size budget before it is decoded (decompression bombs), and so is anything
off the whitelist (a CMYK, lossless or 12-bit JPEG, an animated PNG: cameras send none of them).
Every refusal is an `InputError` naming the camera and frame.

What it does not know: the model, devices other than the one `reference_clip` is asked for, HTTP.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Executor, ThreadPoolExecutor
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass

import cv2
import numpy as np
import simplejpeg
import torch

from planner_service.config import PlannerConfig
from planner_service.image_headers import MAX_PIXELS, Header, InputError, check_png_data, read_header

__all__ = ["MAX_PIXELS", "DecodeLimits", "DecodePool", "DecodeStopped", "InputError", "decode_camera_set",
           "decode_frames", "decode_view", "default_pool", "mosaic", "reference_clip", "reference_patches"]


@dataclass(frozen=True)
class DecodeLimits:
    """Decoded-size budget in bytes, checked from the headers before any decode."""

    max_image_bytes: int = 64 * 2**20  # a 4K 8-bit RGBA PNG takes 58 MB: 33 decoded, 25 for its BGR copy
    max_request_bytes: int = 384 * 2**20  # 24 full-HD 8-bit PNGs are 149 MB


DEFAULT_LIMITS = DecodeLimits()


class DecodeStopped(RuntimeError):
    """`stop()` answered True before an image was decoded (its request is no longer wanted)."""


# -- one view ------------------------------------------------------------------------------------------------

def _header(data: bytes, cfg: PlannerConfig, camera: str | None, frame: int | None, fast: bool,
            limits: DecodeLimits) -> Header:
    """What decoding `data` will take, from its header alone (image_headers.py: the whitelist and the cost)."""
    def cover_of(w: int, h: int) -> tuple[int, int] | None:
        return _cover_size(w, h, cfg) if w >= cfg.resize_width and h >= cfg.resize_height else None

    return read_header(data, camera, frame, cover_of, fast, limits.max_image_bytes)


def _cover_size(w: int, h: int, cfg: PlannerConfig) -> tuple[int, int]:
    """Smallest aspect-preserving size covering the resize size (exactly the resize size for its own aspect)."""
    s = max(cfg.resize_width / w, cfg.resize_height / h)
    return max(cfg.resize_width, round(w * s)), max(cfg.resize_height, round(h * s))


def _to_bgr8(img: np.ndarray, camera: str | None, frame: int | None) -> np.ndarray:
    """Any decoded image -> uint8 (H, W, 3) BGR: 16 bit rounded (v / 257), gray replicated, alpha dropped."""
    if img.dtype == np.uint16:
        img = cv2.convertScaleAbs(img, alpha=1 / 257)  # round(v / 257), no wider temporaries; v / 257 is never x.5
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


def _decode_bgr(data: bytes, cfg: PlannerConfig, camera: str | None, frame: int | None, fast: bool,
                head: _Header | None = None) -> np.ndarray:
    """Decode, resize to cover, center-crop: uint8 (view_h, view_w, 3) BGR (a view into the resized image)."""
    head = head or _header(data, cfg, camera, frame, fast, DEFAULT_LIMITS)
    w, h = head.width, head.height
    if w < cfg.resize_width or h < cfg.resize_height:
        raise InputError("image_too_small", f"image is {w}x{h}, smaller than the "
                         f"{cfg.resize_width}x{cfg.resize_height} resize size", camera, frame)
    nw, nh = _cover_size(w, h, cfg)
    if head.fmt == "jpeg":
        try:  # strict: libjpeg's "corrupt data" warnings are errors; EXIF orientation is not applied
            img = simplejpeg.decode_jpeg(bytes(data), "BGR", min_width=-(-w // head.denom),
                                         min_height=-(-h // head.denom), strict=True)
        except ValueError as exc:
            raise InputError("undecodable", f"JPEG data is corrupt ({exc})", camera, frame) from None
    else:  # PNG: keep 16 bit and alpha so they are converted on purpose, not by accident
        check_png_data(data, head, camera, frame)  # bounded inflate first: libpng would inflate to the end
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError("undecodable", "PNG data could not be decoded", camera, frame)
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

class DecodePool(ThreadPoolExecutor):
    """Decode threads with a bounded backlog: a request's images are admitted together (`admit(n, stop)`) while
    at most `max_pending` images are waiting or decoding; a request that does not fit waits for room until its
    `stop()` says it is no longer wanted (`DecodeStopped`), so the backlog never grows past the bound. The images
    decoding at once hold at most `max_decoded_bytes` of decode memory (`decoding`), all requests together, so
    the threads never decode several of the largest images side by side."""

    def __init__(self, threads: int, max_pending: int, max_decoded_bytes: int = 64 * 2**20):
        super().__init__(max_workers=threads, thread_name_prefix="decode")
        self.max_pending, self._pending = max_pending, 0
        self.max_decoded_bytes, self._decoding = max_decoded_bytes, 0
        self._room = threading.Condition()

    @contextmanager
    def admit(self, n: int, stop: Callable[[], bool] | None = None):
        with self._room:
            while self._pending and self._pending + n > self.max_pending:  # one request alone always fits
                if stop is not None and stop():
                    raise DecodeStopped("decode stopped while waiting for the decode pool")
                self._room.wait(0.01)
            self._pending += n
        try:
            yield
        finally:
            with self._room:
                self._pending -= n
                self._room.notify_all()

    @contextmanager
    def decoding(self, n: int, stop: Callable[[], bool] | None = None):
        """Hold n bytes of the decode memory budget while one image decodes (one image alone always fits)."""
        with self._room:
            while self._decoding and self._decoding + n > self.max_decoded_bytes:
                if stop is not None and stop():
                    raise DecodeStopped("decode stopped while waiting for decode memory")
                self._room.wait(0.01)
            self._decoding += n
        try:
            yield
        finally:
            with self._room:
                self._decoding -= n
                self._room.notify_all()

    @property
    def pending(self) -> int:
        return self._pending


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
                 pool: Executor | None, limits: DecodeLimits | None, stop: Callable[[], bool] | None) -> None:
    """Check every job's decoded-size budget from its header, then decode each job's bytes into its output
    slice, in parallel; the first error in job order is raised."""
    limits = limits or DEFAULT_LIMITS
    heads = [_header(data, cfg, camera, frame, fast, limits) for data, camera, frame, _ in jobs]
    total = sum(hd.decoded_bytes for hd in heads)
    if total > limits.max_request_bytes:
        raise InputError("image_too_large", f"the request's {len(jobs)} images need {total:,d} bytes to decode, "
                         f"over the {limits.max_request_bytes:,d}-byte per-request limit")

    def one(job, head):
        if stop is not None and stop():
            raise DecodeStopped("decode stopped: the request is no longer wanted")
        data, camera, frame, out = job
        with hold(head.decoded_bytes, stop) if hold is not None else nullcontext():
            out[...] = cv2.cvtColor(_decode_bgr(data, cfg, camera, frame, fast, head), cv2.COLOR_BGR2RGB)  # ~15x a flip

    pool = pool or default_pool()
    admit, hold = getattr(pool, "admit", None), getattr(pool, "decoding", None)
    with admit(len(jobs), stop) if admit is not None else nullcontext():
        futures = [pool.submit(one, job, head) for job, head in zip(jobs, heads)]
        try:
            for f in futures:
                f.result()
        except BaseException:
            for f in futures:
                f.cancel()
            for f in futures:  # the admitted backlog is released only once no image of it still runs
                if not f.cancelled():
                    try:
                        f.result()
                    except BaseException:  # noqa: BLE001 - the first error is the one raised
                        pass
            raise


def _view_slice(out: np.ndarray, i: int, cfg: PlannerConfig) -> np.ndarray:
    return out[:, i * cfg.view_width:(i + 1) * cfg.view_width]  # (view_h, view_w, 3) of the mosaic


def decode_camera_set(images: Mapping[str, bytes], cfg: PlannerConfig, frame: int | None = None,
                      fast: bool = True, pool: Executor | None = None, limits: DecodeLimits | None = None,
                      stop: Callable[[], bool] | None = None) -> np.ndarray:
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
    _decode_into(jobs, cfg, fast, pool, limits, stop)
    return out


def decode_frames(images: Mapping[str, bytes], cfg: PlannerConfig, fast: bool = True,
                  pool: Executor | None = None, limits: DecodeLimits | None = None,
                  stop: Callable[[], bool] | None = None) -> np.ndarray:
    """All history frames, keyed "{camera}_{t}" (t = 0 oldest .. history-1 current), exactly that key set
    -> uint8 mosaics (history, view_h, mosaic_width, 3)."""
    expected = {f"{c}_{t}": (c, t) for t in range(cfg.history) for c in cfg.cameras}
    for key in images:
        if key not in expected:
            camera, _, t = str(key).rpartition("_")
            known = camera in cfg.cameras and t.isascii() and t.isdigit()  # e.g. "front_7": a real camera, a frame out of range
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
    _decode_into(jobs, cfg, fast, pool, limits, stop)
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

def reference_patches(mosaics: np.ndarray | torch.Tensor, dtype: torch.dtype,
                      device: torch.device | str | None = None) -> torch.Tensor:
    """`patchify(reference_clip(mosaics)).to(dtype)`, bitwise, in the layout the VAE encoder reads (channels-last):
    uint8 mosaics (B, T, H, W, 3) -> (B, 12, 1 + T, H/2, W/2), channel c*4 + w_off*2 + h_off.

    Without the float clip and its 7-D transposing copy (the slowest part of the demo's Vis. Enc.): four uint8
    copies, one per (h_off, w_off), gather each 2x2 pixel group from the HWC frames as 12 bytes already in
    patchify's order (c, w_off, h_off), and one pass converts and scales them exactly as `reference_clip` does,
    writing the channels-last result."""
    x = torch.from_numpy(np.ascontiguousarray(mosaics)) if isinstance(mosaics, np.ndarray) else mosaics
    if x.dtype != torch.uint8 or x.ndim != 5 or x.shape[-1] != 3 or x.shape[2] % 2 or x.shape[3] % 2:
        raise ValueError(f"mosaics must be uint8 (B, T, H, W, 3) with even H and W, got {x.dtype} {tuple(x.shape)}")
    x = x.to(device) if device is not None else x
    b, t, h, w, _ = x.shape
    hp, wp = h // 2, w // 2
    groups = torch.empty((b, t, hp, wp, 3, 2, 2), dtype=torch.uint8, device=x.device)  # (.., c, w_off, h_off)
    pixels = x.view(b, t, hp, 2, wp, 2, 3)  # (B, T, H', h_off, W', w_off, c)
    for h_off in range(2):
        for w_off in range(2):
            groups[..., w_off, h_off].copy_(pixels[:, :, :, h_off, :, w_off])
    out = torch.empty((b, 12, 1 + t, hp, wp), dtype=dtype, device=x.device, memory_format=torch.channels_last_3d)
    cells = out.permute(0, 2, 3, 4, 1)  # (B, 1 + T, H', W', 12), contiguous
    if dtype == torch.float32:
        torch.div(groups.view(b, t, hp, wp, 12), 127.5, out=cells[:, 1:]).sub_(1.0)  # as reference_clip
    else:
        cells[:, 1:].copy_(groups.view(b, t, hp, wp, 12).to(torch.float32).div_(127.5).sub_(1.0))
    cells[:, 0].copy_(cells[:, 1])  # the causal first chunk: frame 0 again
    return out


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
