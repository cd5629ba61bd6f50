"""Hand-written PNG files (zlib + struct + numpy): every colour type and bit depth, the five row filters, Adam7
interlacing, and the chunk layouts a decoder must refuse or bound.

`png` writes a valid image from a pattern of samples; `chunk` writes any chunk (any type, any CRC), so the
variants — unknown critical chunks, extra IDAT data, inflate bombs, APNG frames, bad CRCs — are a few lines each.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterable

import numpy as np

SIGNATURE = b"\x89PNG\r\n\x1a\n"
CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # samples per pixel as stored (a palette index is one sample)
DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}
ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))


def chunk(kind: bytes, data: bytes = b"", crc: int | None = None, length: int | None = None) -> bytes:
    """length + type + data + CRC (computed unless given: a wrong one tests the check)."""
    crc = zlib.crc32(kind + data) if crc is None else crc
    return struct.pack(">I", len(data) if length is None else length) + kind + data + struct.pack(">I", crc & 0xFFFFFFFF)


def ihdr(width: int, height: int, depth: int, color_type: int, interlace: int = 0, compression: int = 0,
         filter_method: int = 0) -> bytes:
    return chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, depth, color_type, compression, filter_method,
                                      interlace))


def iend() -> bytes:
    return chunk(b"IEND")


def samples(width: int, height: int, color_type: int, depth: int, seed: int = 0, noise: int = 0) -> np.ndarray:
    """A gradient plus `noise` levels of noise: (height, width, channels) integer samples in [0, 2**depth)."""
    rng = np.random.default_rng(seed)
    top = (1 << depth) - 1
    y, x = np.mgrid[0:height, 0:width]
    base = (x * top // max(1, width - 1) + y * top // max(1, 2 * height - 2)) % (top + 1)
    chans = [(base + c * (top // 3 + 1) + rng.integers(0, max(1, min(noise, top // 16)), base.shape)) % (top + 1)
             for c in range(CHANNELS[color_type])]
    return np.stack(chans, -1).astype(np.uint16 if depth == 16 else np.uint8)


def pack_rows(img: np.ndarray, depth: int) -> np.ndarray:
    """(h, w, c) samples -> (h, row bytes) uint8: bits packed MSB first below 8 bit, big-endian at 16."""
    h, w, c = img.shape
    if depth == 16:
        return img.astype(">u2").view(np.uint8).reshape(h, w * c * 2)
    if depth == 8:
        return img.reshape(h, w * c).astype(np.uint8)
    bits = np.unpackbits(img.reshape(h, w * c, 1).astype(np.uint8), axis=2)[:, :, 8 - depth:]
    return np.packbits(bits.reshape(h, -1), axis=1)


def _paeth(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    a, b, c = (v.astype(np.int16) for v in (a, b, c))
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c)).astype(np.uint8)


def filter_rows(rows: np.ndarray, bpp: int, filters: Iterable[int]) -> bytes:
    """Each row prefixed by its filter type (0 none, 1 sub, 2 up, 3 average, 4 paeth) and filtered by it."""
    out, prev = bytearray(), np.zeros(rows.shape[1], np.uint8)
    for row, f in zip(rows, filters):
        left = np.concatenate([np.zeros(bpp, np.uint8), row[:-bpp]]) if len(row) > bpp else np.zeros_like(row)
        upleft = np.concatenate([np.zeros(bpp, np.uint8), prev[:-bpp]]) if len(row) > bpp else np.zeros_like(row)
        pred = {0: np.zeros_like(row), 1: left, 2: prev,
                3: ((left.astype(np.uint16) + prev) // 2).astype(np.uint8), 4: _paeth(left, prev, upleft)}[f % 5]
        out += bytes([f]) + (row - pred).astype(np.uint8).tobytes()
        prev = row
    return bytes(out)


def raw_image(img: np.ndarray, depth: int, interlace: int = 0, filters: Iterable[int] | None = None) -> bytes:
    """The filtered scanlines (all seven Adam7 passes when interlaced), before compression; every row uses the
    Sub filter unless `filters` says otherwise (a gradient then deflates to almost nothing)."""
    bpp = max(1, img.shape[2] * depth // 8)
    passes = ADAM7 if interlace else ((0, 0, 1, 1),)
    out = bytearray()
    for x0, y0, dx, dy in passes:
        sub = img[y0::dy, x0::dx]
        if sub.shape[0] and sub.shape[1]:
            rows = pack_rows(sub, depth)
            out += filter_rows(rows, bpp, filters if filters is not None else [1] * len(rows))
    return bytes(out)


def palette(depth: int) -> bytes:
    """A PLTE of 2**depth entries (a ramp, so every index decodes to a distinct colour)."""
    n = 1 << depth
    ramp = [i * 255 // max(1, n - 1) for i in range(n)]
    return chunk(b"PLTE", b"".join(bytes([v, (i * 97) % 256, 255 - v]) for i, v in enumerate(ramp)))


def png(width: int, height: int, color_type: int = 2, depth: int = 8, *, interlace: int = 0,
        filters: Iterable[int] | None = None, seed: int = 0, extra: Iterable[bytes] = (),
        after_idat: Iterable[bytes] = (), idat_split: int = 0, level: int = 6) -> bytes:
    """A valid PNG of a gradient; extra chunks go before IDAT, after_idat ones between IDAT and IEND;
    idat_split > 0 cuts the zlib stream into IDAT chunks of that many bytes."""
    img = samples(width, height, color_type, depth, seed)
    data = zlib.compress(raw_image(img, depth, interlace, filters), level)
    head = SIGNATURE + ihdr(width, height, depth, color_type, interlace)
    if color_type == 3:
        head += palette(depth)
    step = idat_split or len(data) or 1
    idats = b"".join(chunk(b"IDAT", data[i:i + step]) for i in range(0, max(1, len(data)), step))
    return head + b"".join(extra) + idats + b"".join(after_idat) + iend()


def all_filters(width: int, height: int) -> bytes:
    """One PNG whose rows cycle through the five filter types."""
    return png(width, height, 2, 8, filters=[i % 5 for i in range(height)])


def inflate_bomb(width: int, height: int, extra_bytes: int = 2**30, chunk_bytes: int = 2**20) -> bytes:
    """An 8-bit gray PNG whose single zlib stream inflates to its rows plus `extra_bytes` of zeros
    (1 GiB compresses to about 1 MB): a decoder that inflates past the image's size pays for all of it."""
    raw = bytes(height * (width + 1))  # filter 0 + zero samples
    z = zlib.compressobj(9)
    parts = [z.compress(raw)]
    block = bytes(chunk_bytes)
    for _ in range(extra_bytes // chunk_bytes):
        parts.append(z.compress(block))
    parts.append(z.compress(bytes(extra_bytes % chunk_bytes)))
    parts.append(z.flush())
    data = b"".join(parts)
    idats = b"".join(chunk(b"IDAT", data[i:i + 2**20]) for i in range(0, len(data), 2**20))
    return SIGNATURE + ihdr(width, height, 8, 0) + idats + iend()


def extra_idat(width: int, height: int, extra: bytes | None = None) -> bytes:
    """A valid image followed by one more IDAT after the zlib stream ended (a second stream by default)."""
    more = zlib.compress(bytes(width * height)) if extra is None else extra
    return png(width, height, 0, 8, after_idat=[chunk(b"IDAT", more)])


def unknown_critical(width: int, height: int, kind: bytes = b"XcRt") -> bytes:
    """An unknown chunk whose type's first letter is uppercase: critical, so a decoder must refuse it."""
    return png(width, height, extra=[chunk(kind, b"\x00" * 16)])


def ancillary(width: int, height: int, count: int = 1000, size: int = 0) -> bytes:
    """`count` private ancillary chunks of `size` bytes before IDAT: chunk-walking cost."""
    return png(width, height, extra=[chunk(b"prVt", bytes(size))] * count)


def compressed_text(width: int, height: int, inflated: int = 2**20) -> bytes:
    """zTXt and iCCP chunks whose compressed payloads inflate to `inflated` bytes."""
    payload = zlib.compress(bytes(inflated), 9)
    return png(width, height, extra=[chunk(b"iCCP", b"icc\x00\x00" + payload),
                                     chunk(b"zTXt", b"Comment\x00\x00" + payload)])


def apng(width: int, height: int, frames: int = 2) -> bytes:
    """An animated PNG: acTL, an fcTL before IDAT, then fcTL + fdAT per further frame."""
    def fctl(seq: int) -> bytes:
        return chunk(b"fcTL", struct.pack(">IIIIIHHBB", seq, width, height, 0, 0, 1, 10, 0, 0))
    img = zlib.compress(raw_image(samples(width, height, 2, 8, 1), 8))
    after, seq = [], 1
    for _ in range(frames - 1):
        after += [fctl(seq), chunk(b"fdAT", struct.pack(">I", seq + 1) + img)]
        seq += 2
    return png(width, height, extra=[chunk(b"acTL", struct.pack(">II", frames, 0)), fctl(0)], after_idat=after)


def bad_crc(data: bytes, kind: bytes = b"IDAT") -> bytes:
    """The first `kind` chunk's CRC flipped."""
    i = data.index(kind) - 4
    n = struct.unpack(">I", data[i:i + 4])[0]
    end = i + 8 + n
    return data[:end] + bytes(b ^ 0xFF for b in data[end:end + 4]) + data[end + 4:]


def truncated(data: bytes, fraction: float = 0.5) -> bytes:
    return data[:max(8, int(len(data) * fraction))]
