"""What decoding one camera image will take, read from its bytes before any decoder sees them.

A decoder is only trusted on the files it was fuzzed on, so `read_header` admits a whitelist and refuses the
rest as `unsupported_format`, naming the camera and frame:
- JPEG: baseline, extended or progressive Huffman (SOF0, SOF1, SOF2), 8-bit samples, 1 component (grey) or 3
  (YCbCr/RGB) with 4:4:4, 4:2:2, 4:4:0 or 4:2:0 sampling; markers SOI, APPn, COM, DQT, DHT, DRI, one SOF,
  SOS, RSTn inside scans, EOI, and nothing after EOI. Lossless, hierarchical, arithmetic-coded (SOF3, SOF5-7,
  SOF9-15, DAC, DHP, EXP), 12/16-bit, CMYK/4-component and unknown markers never reach libjpeg.
- PNG: IHDR first, then only PLTE, IDAT (consecutive), IEND and ancillary chunks; an unknown critical chunk,
  an animation (acTL), or more than `_PNG_MAX_ZCHUNKS` compressed ancillary chunks is refused. The image data
  is inflated here with a bounded output (`check_png_data`): it must inflate to exactly the rows the header
  promises; a stream that inflates to more, or data after the stream's end, is refused after at most that many
  bytes of work, so a few MB of compressed zeros never cost gigabytes of inflate.

Work per byte is bounded before decoding: at most `_JPEG_MAX_SEGMENTS` marker segments and `_JPEG_MAX_SCANS`
scans are walked (the entropy-coded data is skipped by a C-speed regular expression, never byte by byte in
Python), and at most `_PNG_MAX_CHUNKS` chunks. `Header.decoded_bytes` is the memory the decode really takes:
the output at the chosen DCT scale, libjpeg's whole-image coefficient buffer for every progressive or
multi-scan (non-interleaved) file, the 8-bit and 3-channel copies a 16-bit, grey or alpha PNG is converted
through, and the resized image.

Conventions: sizes in bytes, images (width, height) in pixels; every refusal is an `InputError`.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Callable
from dataclasses import dataclass

MAX_PIXELS = 8192 * 8192  # decoded-size cap, checked from the header before any pixel is decoded

JPEG_SOI = b"\xff\xd8"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

_JPEG_FRAMES = {0xC0: "baseline", 0xC1: "extended sequential", 0xC2: "progressive"}  # Huffman, decoded
_JPEG_REFUSED_FRAMES = {0xC3: "lossless", 0xC5: "hierarchical", 0xC6: "hierarchical progressive",
                        0xC7: "hierarchical lossless", 0xC9: "arithmetic-coded", 0xCA: "arithmetic progressive",
                        0xCB: "arithmetic lossless", 0xCD: "hierarchical arithmetic",
                        0xCE: "hierarchical arithmetic progressive", 0xCF: "hierarchical arithmetic lossless",
                        0xCC: "arithmetic-coded (DAC)", 0xDE: "hierarchical (DHP)", 0xDF: "hierarchical (EXP)"}
_JPEG_SEGMENTS = frozenset({0xC4, 0xDB, 0xDD, 0xFE, *range(0xE0, 0xF0)})  # DHT DQT DRI COM APPn: skipped
_JPEG_MAX_SEGMENTS = 1024  # a camera frame has ~12; ICC profiles split over APP2 add a few dozen
_JPEG_MAX_SCANS = 64  # progressive scripts use ~10; each scan is a pass over the whole coefficient buffer
# Inside a scan: the next marker, skipping stuffed 0xFF00 and RSTn (linear: one byte after each 0xFF).
_JPEG_NEXT_MARKER = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")
_CHROMA_SAMPLING = frozenset({(1, 1), (2, 1), (1, 2), (2, 2)})  # luma factors of 4:4:4, 4:2:2, 4:4:0, 4:2:0

# PNG colour type -> (channels OpenCV decodes it to, bit depths allowed); a palette expands to BGRA.
_PNG_TYPES = {0: (1, (1, 2, 4, 8, 16)), 2: (3, (8, 16)), 3: (4, (1, 2, 4, 8)), 4: (4, (8, 16)), 6: (4, (8, 16))}
_PNG_SAMPLES = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # samples per pixel as stored
_PNG_MAX_CHUNKS = 8192  # 8 KB IDAT chunks of a 32 MB body are 4096
_PNG_ZCHUNKS = frozenset({b"zTXt", b"iTXt", b"iCCP"})  # libpng inflates these (8 MB each at most)
_PNG_MAX_ZCHUNKS = 8
_PNG_ANIMATION = frozenset({b"acTL", b"fcTL", b"fdAT"})
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))
_INFLATE_STEP = 1 << 20  # bytes inflated per call while checking (the output is counted, then dropped)


class InputError(ValueError):
    """A client image or image set the planner refuses. `code` is machine-readable; camera/frame say where."""

    def __init__(self, code: str, message: str, camera: str | None = None, frame: int | None = None):
        self.code, self.camera, self.frame = code, camera, frame
        where = ", ".join(p for p in (camera and f"camera {camera!r}", frame is not None and f"frame {frame}") if p)
        super().__init__(f"{where}: {message}" if where else message)


@dataclass(frozen=True)
class Header:
    fmt: str  # "jpeg" | "png"
    width: int
    height: int
    denom: int  # JPEG DCT scale denominator the decode will use (1 = full size; always 1 for PNG)
    decoded_bytes: int  # peak memory the decode, conversion and resize take, from the header
    idat: tuple[tuple[int, int], ...] = ()  # PNG: (start, end) of each IDAT chunk's data
    raw_bytes: int = 0  # PNG: what the IDAT stream must inflate to (filter bytes included)


@dataclass(frozen=True)
class _Jpeg:
    width: int
    height: int
    sampling: tuple[tuple[int, int], ...]  # (h, v) factor per component
    buffered: bool  # progressive or multi-scan: libjpeg keeps every coefficient of the image


def read_header(data: bytes, camera: str | None, frame: int | None,
                cover_of: Callable[[int, int], tuple[int, int] | None], scale: bool, max_image_bytes: int) -> Header:
    """The whitelist and the cost of decoding `data`. `cover_of(w, h)` is the size a w x h image is resized to
    (None for one too small to be decoded, which the caller refuses); `scale`: a JPEG is decoded at the smallest
    DCT scale (1/8, 1/4, 1/2) whose output still covers that size."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InputError("bad_image_type", f"image must be bytes, got {type(data).__name__}", camera, frame)
    data = bytes(data) if not isinstance(data, bytes) else data
    if len(data) == 0:
        raise InputError("empty_image", "image is empty (0 bytes)", camera, frame)
    if data.startswith(JPEG_SOI):
        jpeg = _read_jpeg(data, camera, frame)
        w, h = jpeg.width, jpeg.height
        _check_pixels(w, h, camera, frame)
        cover, denom = cover_of(w, h), 1
        if scale and cover is not None:  # libjpeg rounds a scaled size up
            denom = next((d for d in (8, 4, 2) if -(-w // d) >= cover[0] and -(-h // d) >= cover[1]), 1)
        decoded = -(-w // denom) * -(-h // denom) * 3 + _resized_bytes(w, h, cover)
        if jpeg.buffered:
            decoded += _coefficient_bytes(jpeg)
        note = f"{len(jpeg.sampling)} components" + (", progressive or multi-scan" if jpeg.buffered else "")
        header = Header("jpeg", w, h, denom, decoded)
    elif data.startswith(PNG_SIGNATURE):
        w, h, depth, color, interlaced, idat = _read_png(data, camera, frame)
        _check_pixels(w, h, camera, frame)
        cover = cover_of(w, h)
        channels, sample_bytes = _PNG_TYPES[color][0], 2 if depth == 16 else 1
        decoded = w * h * channels * sample_bytes + _resized_bytes(w, h, cover)
        decoded += w * h * channels if sample_bytes == 2 else 0  # rounded to 8 bit first
        decoded += w * h * 3 if channels != 3 else 0  # grey, palette and alpha go through a BGR copy
        raw = _png_raw_bytes(w, h, depth * _PNG_SAMPLES[color], interlaced)
        note = f"{channels} channels x {8 * sample_bytes} bit"
        header = Header("png", w, h, 1, decoded, idat, raw)
    else:
        raise InputError("unsupported_format", f"image is neither JPEG nor PNG (starts {data[:4].hex()})",
                         camera, frame)
    if header.decoded_bytes > max_image_bytes:
        raise InputError("image_too_large", f"image ({w}x{h}, {note}) needs {header.decoded_bytes:,d} bytes to "
                         f"decode, over the {max_image_bytes:,d}-byte per-image limit", camera, frame)
    return header


def _check_pixels(w: int, h: int, camera: str | None, frame: int | None) -> None:
    if w * h > MAX_PIXELS:
        raise InputError("image_too_large", f"image is {w}x{h}, over the {MAX_PIXELS}-pixel limit", camera, frame)
    if w == 0 or h == 0:
        raise InputError("undecodable", f"image header says {w}x{h}", camera, frame)


def _resized_bytes(w: int, h: int, cover: tuple[int, int] | None) -> int:
    return 0 if cover is None else cover[0] * cover[1] * 3


def _coefficient_bytes(jpeg: _Jpeg) -> int:
    """libjpeg's whole-image coefficient buffer: 64 int16 per block, each component's blocks rounded up to its
    sampling factors (jdcoefct.c)."""
    hmax, vmax = max(h for h, _ in jpeg.sampling), max(v for _, v in jpeg.sampling)
    total = 0
    for h, v in jpeg.sampling:
        bw, bh = -(-jpeg.width * h // (8 * hmax)), -(-jpeg.height * v // (8 * vmax))
        total += -(-bw // h) * h * (-(-bh // v) * v) * 128
    return total


def _read_jpeg(data: bytes, camera: str | None, frame: int | None) -> _Jpeg:
    """Walk the marker segments and scans up to EOI, refusing what is not on the whitelist."""
    def refuse(code: str, message: str):
        return InputError(code, message, camera, frame)

    i, n, segments, scans = 2, len(data), 0, 0
    sof: tuple[int, int, tuple] | None = None
    buffered = False
    while True:
        if i + 2 > n:
            raise refuse("undecodable", "JPEG is truncated (no end-of-image marker)")
        if data[i] != 0xFF:
            raise refuse("undecodable", f"JPEG marker expected at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if marker == 0xD9:  # EOI
            if i + 2 != n:
                raise refuse("unsupported_format", f"JPEG has {n - i - 2} bytes after its end-of-image marker")
            break
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # TEM, a stray RSTn: no length, libjpeg skips them
            i += 2
            continue
        segments += 1
        if segments > _JPEG_MAX_SEGMENTS:
            raise refuse("unsupported_format", f"JPEG has more than {_JPEG_MAX_SEGMENTS} marker segments")
        if i + 4 > n:
            raise refuse("undecodable", "JPEG is truncated inside a marker segment")
        length = int.from_bytes(data[i + 2:i + 4], "big")
        end = i + 2 + length
        if length < 2 or end > n:
            raise refuse("undecodable", f"JPEG marker 0x{marker:02X} at byte {i} has a broken length")
        body = data[i + 4:end]
        if marker in _JPEG_FRAMES:
            if sof is not None:
                raise refuse("undecodable", "JPEG has more than one start-of-frame marker")
            sof = _read_sof(marker, body, refuse)
            buffered = marker == 0xC2
        elif marker == 0xDA:  # SOS: its header, then the entropy-coded data up to the next marker
            if sof is None:
                raise refuse("undecodable", "JPEG header is broken (no frame size before the scan)")
            scans += 1
            if scans > _JPEG_MAX_SCANS:
                raise refuse("unsupported_format", f"JPEG has more than {_JPEG_MAX_SCANS} scans")
            if not body or len(body) != 4 + 2 * body[0] or not 1 <= body[0] <= len(sof[2]):
                raise refuse("undecodable", "JPEG scan header is broken")
            if scans == 1 and body[0] < len(sof[2]):
                buffered = True  # one scan per component (or a few): libjpeg buffers the whole image
            if not buffered and scans > 1:
                raise refuse("undecodable", "a single-scan JPEG has a second scan")
            found = _JPEG_NEXT_MARKER.search(data, end)
            if found is None:
                raise refuse("undecodable", "JPEG is truncated (no end-of-image marker)")
            i = found.start()
            continue
        elif marker in _JPEG_REFUSED_FRAMES:
            raise refuse("unsupported_format", f"JPEG is {_JPEG_REFUSED_FRAMES[marker]} (marker 0x{marker:02X}); "
                         f"only baseline, extended and progressive Huffman JPEGs are decoded")
        elif marker not in _JPEG_SEGMENTS:
            raise refuse("unsupported_format", f"JPEG has an unsupported marker 0x{marker:02X} at byte {i}")
        i = end
    if sof is None or scans == 0:
        raise refuse("undecodable", "JPEG header is broken (no frame size before the scan)")
    return _Jpeg(sof[0], sof[1], sof[2], buffered)


def _read_sof(marker: int, body: bytes, refuse) -> tuple[int, int, tuple]:
    """(width, height, sampling per component) of a whitelisted frame header."""
    if len(body) < 6:
        raise refuse("undecodable", "JPEG frame header is broken")
    precision, h, w, components = body[0], int.from_bytes(body[1:3], "big"), int.from_bytes(body[3:5], "big"), body[5]
    if precision != 8:
        raise refuse("unsupported_format", f"JPEG has {precision}-bit samples; only 8-bit JPEGs are decoded")
    if components not in (1, 3):
        raise refuse("unsupported_format", f"JPEG has {components} colour components; only YCbCr (3) or "
                     f"grayscale (1) camera frames are decoded")
    if len(body) != 6 + 3 * components:
        raise refuse("undecodable", "JPEG frame header is broken")
    if h == 0:
        raise refuse("unsupported_format", "JPEG gives its height in a DNL marker; it must be in the frame header")
    sampling = tuple((body[7 + 3 * c] >> 4, body[7 + 3 * c] & 15) for c in range(components))
    if components == 1:
        ok = 1 <= sampling[0][0] <= 4 and 1 <= sampling[0][1] <= 4
    else:
        ok = sampling[0] in _CHROMA_SAMPLING and sampling[1] == sampling[2] == (1, 1)
    if not ok:
        raise refuse("unsupported_format", f"JPEG has sampling factors {sampling}; only 4:4:4, 4:2:2, 4:4:0 and "
                     f"4:2:0 are decoded")
    return w, h, sampling


def _read_png(data: bytes, camera: str | None, frame: int | None):
    """(width, height, bit depth, colour type, interlaced, IDAT data ranges), the chunk list on the whitelist."""
    def refuse(code: str, message: str):
        return InputError(code, message, camera, frame)

    n, pos, chunks, zchunks = len(data), 8, 0, 0
    ihdr, idat, iend, idat_done = None, [], False, False
    while pos + 12 <= n and not iend:
        length, kind = int.from_bytes(data[pos:pos + 4], "big"), data[pos + 4:pos + 8]
        start, end = pos + 8, pos + 12 + length
        chunks += 1
        if length > 2**31 - 1 or end > n:
            raise refuse("undecodable", f"PNG chunk {kind!r} at byte {pos} runs past the end of the file")
        if chunks > _PNG_MAX_CHUNKS:
            raise refuse("unsupported_format", f"PNG has more than {_PNG_MAX_CHUNKS} chunks")
        if ihdr is None and kind != b"IHDR":
            raise refuse("undecodable", "PNG header is broken (no IHDR chunk)")
        if kind == b"IHDR":
            if ihdr is not None or length != 13:
                raise refuse("undecodable", "PNG header is broken (IHDR)")
            ihdr = data[start:start + 13]
        elif kind == b"IDAT":
            if idat_done:
                raise refuse("unsupported_format", "PNG image data is split by another chunk")
            idat.append((start, start + length))
        elif kind == b"IEND":
            iend = True
        elif kind in _PNG_ANIMATION:
            raise refuse("unsupported_format", "PNG is animated (APNG); camera frames are single images")
        elif kind != b"PLTE" and not kind[0] & 0x20:  # an unknown critical chunk: its data would matter
            raise refuse("unsupported_format", f"PNG has an unknown critical chunk {kind!r}")
        elif kind in _PNG_ZCHUNKS:
            zchunks += 1
            if zchunks > _PNG_MAX_ZCHUNKS:
                raise refuse("unsupported_format", f"PNG has more than {_PNG_MAX_ZCHUNKS} compressed text or "
                             f"profile chunks")
        if idat and kind != b"IDAT":
            idat_done = True
        pos = end
    if ihdr is None:
        raise refuse("undecodable", "PNG header is broken (no IHDR chunk)")
    if not iend or not idat:
        raise refuse("undecodable", "PNG is truncated (no image data or no IEND chunk)")
    if pos != n:
        raise refuse("unsupported_format", f"PNG has {n - pos} bytes after its IEND chunk")
    w, h = int.from_bytes(ihdr[0:4], "big"), int.from_bytes(ihdr[4:8], "big")
    depth, color, compression, filtering, interlace = ihdr[8], ihdr[9], ihdr[10], ihdr[11], ihdr[12]
    if color not in _PNG_TYPES or depth not in _PNG_TYPES[color][1] or compression or filtering or interlace > 1:
        raise refuse("undecodable", f"PNG header is broken (bit depth {depth}, colour type {color}, compression "
                     f"{compression}, filter {filtering}, interlace {interlace})")
    return w, h, depth, color, interlace == 1, tuple(idat)


def _png_raw_bytes(w: int, h: int, bits_per_pixel: int, interlaced: bool) -> int:
    """The inflated size of the image data: one filter byte plus the packed samples per row, of each Adam7 pass."""
    passes = _ADAM7 if interlaced else ((0, 0, 1, 1),)
    total = 0
    for x0, y0, dx, dy in passes:
        pw, ph = -(-(w - x0) // dx), -(-(h - y0) // dy)
        if pw > 0 and ph > 0:
            total += ph * (1 + -(-pw * bits_per_pixel // 8))
    return total


def check_png_data(data: bytes, header: Header, camera: str | None, frame: int | None) -> None:
    """Inflate the IDAT stream with a bounded output: exactly `header.raw_bytes`, then its end, nothing after.
    The work is at most one inflate of what the header promises, whatever the stream holds."""
    stream = b"".join(memoryview(data)[s:e] for s, e in header.idat)
    inflate, budget, produced, pending = zlib.decompressobj(), header.raw_bytes + 1, 0, stream
    try:
        while not inflate.eof and produced < budget:
            out = inflate.decompress(pending, min(budget - produced, _INFLATE_STEP))  # counted, then dropped
            produced += len(out)
            pending = inflate.unconsumed_tail
            if not out and not pending:
                break  # the input is used up and the stream has not ended
    except zlib.error as exc:
        raise InputError("undecodable", f"PNG image data is corrupt ({exc})", camera, frame) from None
    if produced > header.raw_bytes:
        raise InputError("unsupported_format", f"PNG image data inflates to more than the {header.raw_bytes:,d} "
                         f"bytes its {header.width}x{header.height} header needs", camera, frame)
    if produced < header.raw_bytes or not inflate.eof:
        raise InputError("undecodable", "PNG image data is truncated (it inflates to fewer bytes than its header "
                         "needs, or its zlib stream does not end)", camera, frame)
    if inflate.unused_data:
        raise InputError("unsupported_format", f"PNG has {len(inflate.unused_data)} bytes of data after the end of "
                         f"its image data stream", camera, frame)
