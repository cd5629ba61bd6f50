"""Image generators for the fuzz seed corpus and for tests: hand-written JPEG and PNG files of every kind a
client can send (forge_jpeg, forge_png), photo-like encodes from OpenCV and simplejpeg, and `corpus(cfg)`, the
whole seed set at sizes that matter for a config.

`corpus(cfg)` holds small files the fuzzer mutates quickly (a few hundred bytes to a few hundred KB): each
frame type, scan layout, colour type and bit depth at the config's minimum size, twice it (the reduced DCT
decode) and full HD where a hand-written file stays small. `corpus(cfg, heavy=True)` adds the resource-abuse
inputs at full size (an 8192x8192 multi-scan JPEG, 1.9 million COM segments, a full-HD lossless JPEG, a PNG that
inflates to `bomb_bytes` of zeros): too large to mutate, they are replayed one per child process to measure
what each costs.
"""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np
import simplejpeg

from fuzz import forge_jpeg as fj
from fuzz import forge_png as fp
from fuzz.forge_jpeg import jpeg, many_comments  # noqa: F401 - the generators, importable from here
from fuzz.forge_png import apng, inflate_bomb, png  # noqa: F401

FULL_HD = (1920, 1080)
REFUSED_SOF = (0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF)  # lossless, hierarchical, arithmetic


def photo(width: int, height: int, seed: int = 0, noise: float = 6.0) -> np.ndarray:
    """uint8 (h, w, 3) RGB: smooth gradients, a few hard-edged blocks and mild noise, like a camera frame."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32) / max(width, height)
    img = np.stack([200 * x + 30, 150 * y + 50, 100 + 80 * np.sin(6 * x + 3 * y)], -1)
    for _ in range(8):
        x0, y0 = int(rng.uniform(0, width * 0.8)), int(rng.uniform(0, height * 0.8))
        img[y0:y0 + height // 6, x0:x0 + width // 6] = rng.uniform(0, 255, 3)
    img += rng.normal(0, noise, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def cv2_jpeg(rgb: np.ndarray, quality: int = 90, progressive: bool = False) -> bytes:
    params = [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)]
    return cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), params)[1].tobytes()


def simple_jpeg(rgb: np.ndarray, quality: int = 90, subsampling: str = "420", gray: bool = False) -> bytes:
    if gray:
        return simplejpeg.encode_jpeg(np.ascontiguousarray(rgb[..., :1]), quality, "GRAY", "Gray")
    return simplejpeg.encode_jpeg(np.ascontiguousarray(rgb), quality, "RGB", subsampling)


def lossless_rgb(width: int, height: int) -> bytes:
    """A valid lossless (SOF3) JPEG that libjpeg reads as RGB (Adobe transform 0, no JFIF): one bit per sample,
    full HD is ~0.78 MB. libjpeg-turbo decodes it at full scale but crashes in a reduced-scale decode."""
    return jpeg(width, height, mode="lossless", adobe_transform=0, jfif_app=False)


def _jpeg_seeds(w: int, h: int, tag: str) -> Iterator[tuple[str, bytes]]:
    """Hand-written JPEGs of every kind at one size."""
    yield f"jpeg-{tag}-baseline420", jpeg(w, h)
    yield f"jpeg-{tag}-baseline444", jpeg(w, h, sampling="444")
    yield f"jpeg-{tag}-baseline422", jpeg(w, h, sampling="422")
    yield f"jpeg-{tag}-gray", jpeg(w, h, components=1)
    yield f"jpeg-{tag}-extended", jpeg(w, h, sof_type=0xC1)
    yield f"jpeg-{tag}-progressive", jpeg(w, h, mode="progressive")
    yield f"jpeg-{tag}-progressive-gray", jpeg(w, h, mode="progressive", components=1)
    yield f"jpeg-{tag}-multiscan", jpeg(w, h, mode="multiscan", sampling="444")
    yield f"jpeg-{tag}-restart", jpeg(w, h, restart=2)
    yield f"jpeg-{tag}-restart-progressive", jpeg(w, h, mode="progressive", restart=3)
    yield f"jpeg-{tag}-segments", jpeg(w, h, comments=40, apps=8)
    yield f"jpeg-{tag}-rgb-adobe", jpeg(w, h, sampling="444", adobe_transform=0, jfif_app=False)
    yield f"jpeg-{tag}-cmyk", jpeg(w, h, components=4, sampling="444", adobe_transform=0, jfif_app=False)
    yield f"jpeg-{tag}-ycck", jpeg(w, h, components=4, sampling="444", adobe_transform=2, jfif_app=False)
    yield f"jpeg-{tag}-12bit", jpeg(w, h, precision=12)
    yield f"jpeg-{tag}-lossless-ycc", jpeg(w, h, mode="lossless")
    yield f"jpeg-{tag}-lossless-rgb", lossless_rgb(w, h)
    yield f"jpeg-{tag}-arithmetic", jpeg(w, h, mode="arithmetic")
    yield f"jpeg-{tag}-arithmetic-progressive", jpeg(w, h, mode="arithmetic", sof_type=0xCA)
    yield f"jpeg-{tag}-hierarchical", jpeg(w, h, mode="hierarchical")
    for t in REFUSED_SOF:
        yield f"jpeg-{tag}-sof{t:02x}", jpeg(w, h, sof_type=t)
    base = jpeg(w, h)
    yield f"jpeg-{tag}-truncated", fj.truncated(base, 0.8)
    yield f"jpeg-{tag}-no-eoi", jpeg(w, h, eoi_marker=False)
    yield f"jpeg-{tag}-trailing", jpeg(w, h, trailing=b"\x00" * 64 + jpeg(w, h))


def _png_seeds(w: int, h: int, tag: str) -> Iterator[tuple[str, bytes]]:
    for ct, depths in fp.DEPTHS.items():
        for depth in depths:
            yield f"png-{tag}-ct{ct}-d{depth}", png(w, h, ct, depth)
            yield f"png-{tag}-ct{ct}-d{depth}-adam7", png(w, h, ct, depth, interlace=1)
    yield f"png-{tag}-filters", fp.all_filters(w, h)
    yield f"png-{tag}-split-idat", png(w, h, idat_split=64)
    yield f"png-{tag}-extra-idat", fp.extra_idat(w, h)
    yield f"png-{tag}-extra-inflate", fp.inflate_bomb(w, h, extra_bytes=2**20)
    yield f"png-{tag}-unknown-critical", fp.unknown_critical(w, h)
    yield f"png-{tag}-ancillary", fp.ancillary(w, h, count=200)
    yield f"png-{tag}-ztxt-iccp", fp.compressed_text(w, h, inflated=2**16)
    yield f"png-{tag}-apng", fp.apng(w, h)
    good = png(w, h)
    yield f"png-{tag}-bad-crc-idat", fp.bad_crc(good)
    yield f"png-{tag}-bad-crc-ihdr", fp.bad_crc(good, b"IHDR")
    yield f"png-{tag}-truncated", fp.truncated(good, 0.7)
    yield f"png-{tag}-trailing", good + b"\x00" * 64


def corpus(cfg, heavy: bool = False, bomb_bytes: int = 2**30) -> Iterator[tuple[str, bytes]]:
    """(name, bytes) of the whole seed set for `cfg` (its resize size is the smallest image it decodes)."""
    w, h = cfg.resize_width, cfg.resize_height
    yield from _jpeg_seeds(w, h, "min")
    yield from _jpeg_seeds(2 * w, 2 * h, "2x")
    for name in ("baseline420", "progressive", "multiscan", "restart"):
        kind = {"baseline420": {}, "progressive": {"mode": "progressive"}, "multiscan": {"mode": "multiscan"},
                "restart": {"restart": 16}}[name]
        yield f"jpeg-fullhd-{name}", jpeg(*FULL_HD, **kind)
    yield from _png_seeds(w, h, "min")
    img = photo(w, h)
    yield "photo-min-cv2", cv2_jpeg(img)
    yield "photo-min-cv2-progressive", cv2_jpeg(img, progressive=True)
    yield "photo-min-sj444", simple_jpeg(img, subsampling="444")
    yield "photo-min-sjgray", simple_jpeg(img, gray=True)
    yield "photo-2x-cv2", cv2_jpeg(photo(2 * w, 2 * h, seed=1))
    yield "photo-fullhd-cv2", cv2_jpeg(photo(*FULL_HD, seed=3, noise=2), quality=75)
    yield "photo-min-png", cv2.imencode(".png", img[..., ::-1].copy())[1].tobytes()
    if heavy:
        big = photo(*FULL_HD, seed=2)
        yield "heavy-photo-fullhd-cv2", cv2_jpeg(big)
        yield "heavy-photo-fullhd-progressive", cv2_jpeg(big, progressive=True)
        yield "heavy-photo-fullhd-sj", simple_jpeg(big)
        yield "heavy-photo-fullhd-png", cv2.imencode(".png", big[..., ::-1].copy())[1].tobytes()
        yield "heavy-multiscan-8192", jpeg(8192, 8192, mode="multiscan", sampling="444")
        yield "heavy-progressive-8192", jpeg(8192, 8192, mode="progressive", sampling="444")
        yield "heavy-com-1.9M", many_comments(w, h, 1_900_000)
        yield "heavy-lossless-rgb-fullhd", lossless_rgb(*FULL_HD)
        yield "heavy-lossless-ycc-fullhd", jpeg(*FULL_HD, mode="lossless")
        yield "heavy-png-inflate-bomb", inflate_bomb(*FULL_HD, extra_bytes=bomb_bytes)
        yield "heavy-png-ancillary-100k", fp.ancillary(w, h, count=100_000)
        yield "heavy-png-ztxt-64M", fp.compressed_text(w, h, inflated=64 * 2**20)
