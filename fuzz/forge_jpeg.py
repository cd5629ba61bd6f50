"""Hand-written JPEG files of flat mid-gray images: every frame type, scan layout and marker a client can send.

Each block codes DC difference 0 and an immediate end-of-block, with single-symbol Huffman tables (one DC code,
category 0, and one AC code, 0x00 = EOB, each of length 1 and value 0), so a block costs 2 bits (1 bit in a
progressive scan, 1 bit per sample in a lossless one) and the entropy-coded data is zero bytes padded with 1-bits:
an 8192x8192 file is well under a megabyte and written in milliseconds. With a quantization table of ones every
sample decodes to 128. Markers are written by small functions (`soi`, `app`, `com`, `dqt`, `dht`, `sof`, `dri`,
`sos`, `eoi`, ...) that take any type byte or field value, so broken headers are as easy to write as valid ones;
`jpeg` puts them together into the layouts the service may meet.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

SAMPLING = {"444": ((1, 1), (1, 1), (1, 1)), "420": ((2, 2), (1, 1), (1, 1)), "422": ((2, 1), (1, 1), (1, 1))}


# -- marker segments -------------------------------------------------------------------------------------------

def segment(marker: int, payload: bytes = b"", length: int | None = None) -> bytes:
    """FF marker + big-endian length (payload + 2 unless given) + payload."""
    return bytes([0xFF, marker]) + struct.pack(">H", (len(payload) + 2 if length is None else length) & 0xFFFF) + payload


def soi() -> bytes:
    return b"\xff\xd8"


def eoi() -> bytes:
    return b"\xff\xd9"


def app(n: int, payload: bytes) -> bytes:
    return segment(0xE0 + n, payload)


def jfif() -> bytes:
    return app(0, b"JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00")


def adobe(transform: int) -> bytes:
    """APP14 Adobe: transform 0 = none (RGB/CMYK), 1 = YCbCr, 2 = YCCK."""
    return app(14, b"Adobe" + struct.pack(">HHHB", 100, 0, 0, transform))


def com(text: bytes = b"") -> bytes:
    return segment(0xFE, text)


def dqt(table: int = 0, precision16: bool = False, value: int = 1) -> bytes:
    body = struct.pack(">64H", *[value] * 64) if precision16 else bytes([value]) * 64
    return segment(0xDB, bytes([(int(precision16) << 4) | table]) + body)


def dht(cls: int, table: int, counts: Sequence[int], symbols: Sequence[int]) -> bytes:
    """One Huffman table: class 0 = DC (and lossless), 1 = AC; counts = codes of length 1..16."""
    counts = list(counts) + [0] * (16 - len(counts))
    return segment(0xC4, bytes([(cls << 4) | table]) + bytes(counts) + bytes(symbols))


def single_dc(table: int = 0) -> bytes:
    return dht(0, table, [1], [0x00])  # category 0 (difference 0) is code "0"


def single_ac(table: int = 0) -> bytes:
    return dht(1, table, [1], [0x00])  # EOB is code "0"


def frame_body(width: int, height: int, components: Sequence[tuple[int, int, int, int]], precision: int = 8) -> bytes:
    """SOF/DHP payload; components are (id, h, v, quant table)."""
    out = struct.pack(">BHHB", precision, height & 0xFFFF, width & 0xFFFF, len(components))
    return out + b"".join(bytes([c, (h << 4) | v, q]) for c, h, v, q in components)


def sof(kind: int, width: int, height: int, components, precision: int = 8) -> bytes:
    """Start of frame of any type: 0xC0 baseline, C1 extended, C2 progressive, C3 lossless, C5-C7 hierarchical,
    C9-CB arithmetic, CD-CF hierarchical arithmetic (or any other byte, to test the refusal)."""
    return segment(kind, frame_body(width, height, components, precision))


def dhp(width: int, height: int, components, precision: int = 8) -> bytes:
    return segment(0xDE, frame_body(width, height, components, precision))


def exp(h: int = 1, v: int = 1) -> bytes:
    return segment(0xDF, bytes([(h << 4) | v]))


def dri(interval: int) -> bytes:
    return segment(0xDD, struct.pack(">H", interval))


def dac(entries: Sequence[tuple[int, int, int]] = ((0, 0, 0x10), (1, 0, 5))) -> bytes:
    """Arithmetic conditioning: (class, table, value)."""
    return segment(0xCC, b"".join(bytes([(c << 4) | t, v]) for c, t, v in entries))


def sos(selectors: Sequence[tuple[int, int, int]], ss: int = 0, se: int = 63, ah: int = 0, al: int = 0) -> bytes:
    """Start of scan; selectors are (component id, DC table, AC table). Lossless: ss = predictor, se = 0."""
    body = bytes([len(selectors)]) + b"".join(bytes([c, (d << 4) | a]) for c, d, a in selectors)
    return segment(0xDA, body + bytes([ss, se, (ah << 4) | al]))


# -- entropy-coded data ----------------------------------------------------------------------------------------

def zero_bits(nbits: int) -> bytes:
    """nbits of code "0", padded with 1-bits to a byte boundary (never 0xFF, so no byte stuffing is needed)."""
    full, rest = divmod(nbits, 8)
    return bytes(full) + (bytes([(1 << (8 - rest)) - 1]) if rest else b"")


def scan_data(units: int, bits_per_unit: int, restart: int = 0) -> bytes:
    """`units` MCUs of `bits_per_unit` zero bits; with a restart interval an RSTn marker ends every interval."""
    if not restart or restart >= units:
        return zero_bits(units * bits_per_unit)
    out, k = bytearray(), 0
    for start in range(0, units, restart):
        out += zero_bits(min(restart, units - start) * bits_per_unit)
        if start + restart < units:
            out += bytes([0xFF, 0xD0 + k % 8])
            k += 1
    return bytes(out)


def _ceil(a: int, b: int) -> int:
    return -(-a // b)


def component_blocks(width: int, height: int, sampling, index: int) -> int:
    """Blocks of one component in a non-interleaved scan (its own size, not padded to the MCU)."""
    hmax, vmax = max(h for h, _ in sampling), max(v for _, v in sampling)
    h, v = sampling[index]
    return _ceil(_ceil(width * h, hmax), 8) * _ceil(_ceil(height * v, vmax), 8)


def interleaved(width: int, height: int, sampling) -> tuple[int, int]:
    """(MCUs, blocks per MCU) of an interleaved scan."""
    hmax, vmax = max(h for h, _ in sampling), max(v for _, v in sampling)
    return _ceil(width, 8 * hmax) * _ceil(height, 8 * vmax), sum(h * v for h, v in sampling)


# -- whole files -----------------------------------------------------------------------------------------------

def jpeg(width: int, height: int, *, components: int = 3, sampling: str = "420", mode: str = "baseline",
         sof_type: int | None = None, precision: int = 8, restart: int = 0, comments: int = 0,
         apps: int = 0, adobe_transform: int | None = None, jfif_app: bool = True, trailing: bytes = b"",
         eoi_marker: bool = True) -> bytes:
    """A flat mid-gray JPEG. mode: "baseline" (one interleaved scan), "multiscan" (one baseline scan per
    component: libjpeg then keeps the whole image's coefficients), "progressive" (a DC scan and one AC scan per
    component), "lossless" (SOF3, predictor 1, one bit per sample), "arithmetic" (SOF9 + DAC; zero bytes as
    data) or "hierarchical" (DHP + SOF5 + EXP). sof_type overrides the frame's type byte; comments/apps add
    that many empty COM / APP1 segments; adobe_transform adds an APP14 Adobe segment (without the JFIF APP0,
    jfif_app=False, transform 0 makes libjpeg read 3 components as RGB)."""
    samp = ((1, 1),) if components == 1 else SAMPLING[sampling][:3] + ((1, 1),) * (components - 3)
    if mode == "lossless":
        samp = ((1, 1),) * components
    comps = [(i + 1, h, v, 0) for i, (h, v) in enumerate(samp)]
    default_type = {"baseline": 0xC0 if precision == 8 else 0xC1, "multiscan": 0xC0, "progressive": 0xC2,
                    "lossless": 0xC3, "arithmetic": 0xC9, "hierarchical": 0xC5}[mode]
    head = bytearray(soi() + (jfif() if jfif_app else b""))
    head += com() * comments + app(1, b"") * apps
    if adobe_transform is not None:
        head += adobe(adobe_transform)
    if mode != "lossless":
        head += dqt(0, precision16=precision > 8)
    if mode == "arithmetic":
        head += dac()
    else:
        head += single_dc() + single_ac()
    if mode == "hierarchical":
        head += dhp(width, height, comps, precision) + exp(1, 1)
    head += sof(default_type if sof_type is None else sof_type, width, height, comps, precision)
    if restart:
        head += dri(restart)
    selectors = [(c, 0, 0) for c, *_ in comps]
    body = bytearray()
    if mode == "lossless":
        body += sos(selectors, ss=1, se=0) + scan_data(width * height, components, restart)
    elif mode == "multiscan":
        for i, sel in enumerate(selectors):
            body += sos([sel]) + scan_data(component_blocks(width, height, samp, i), 2, restart)
    elif mode == "progressive":
        units, per = interleaved(width, height, samp) if components > 1 else (component_blocks(width, height, samp, 0), 1)
        body += sos(selectors, 0, 0) + scan_data(units, per, restart)
        for i, sel in enumerate(selectors):
            body += sos([sel], 1, 63) + scan_data(component_blocks(width, height, samp, i), 1, restart)
    else:
        units, per = interleaved(width, height, samp) if components > 1 else (component_blocks(width, height, samp, 0), 1)
        body += sos(selectors) + scan_data(units, 2 * per, restart)
    return bytes(head + body) + (eoi() if eoi_marker else b"") + trailing


def many_comments(width: int, height: int, count: int = 1_900_000) -> bytes:
    """A valid small JPEG preceded by `count` empty COM segments (4 bytes each): marker-parsing cost."""
    return jpeg(width, height, comments=count)


def truncated(data: bytes, fraction: float = 0.5) -> bytes:
    return data[:max(2, int(len(data) * fraction))]
