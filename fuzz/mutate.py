"""Structure-aware mutation of seed images: the fuzzer's bytes (through atheris's FuzzedDataProvider) pick a seed
and then edit its header fields and markers, so every input is still a plausible JPEG or PNG whose one odd field
reaches the decoder (a byte-level mutation of a JPEG mostly breaks the entropy data and is refused early).

JPEG: the frame type byte, precision, component count, sampling factors, size, scan parameters, segment
lengths and marker types; segments dropped, duplicated or inserted (DHT, DQT, DRI, DAC, DHP, COM, APPn, SOF,
SOS); entropy data cut or given stray markers. PNG: IHDR fields, chunk types, lengths and CRCs; chunks dropped,
duplicated or inserted; IDAT data replaced by a zlib stream of random rows of about the expected size.
"""

from __future__ import annotations

import re
import struct
import zlib

import atheris

from fuzz import forge_jpeg as fj
from fuzz import forge_png as fp

_NEXT_MARKER = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")
_SIZES = (0, 1, 7, 8, 9, 16, 37, 65, 256, 455, 1080, 1920, 4096, 8192, 8193, 32767, 65535)
_PNG_TYPES = (b"IHDR", b"PLTE", b"IDAT", b"IEND", b"tRNS", b"acTL", b"fcTL", b"fdAT", b"zTXt", b"iCCP", b"iTXt",
              b"tEXt", b"sBIT", b"gAMA", b"cHRM", b"pHYs", b"eXIf", b"sRGB", b"bKGD", b"XcRt", b"idat")


# -- JPEG: a list of [marker, payload, length override] segments and raw (entropy-coded) pieces ---------------

def split_jpeg(data: bytes) -> list:
    """[marker, payload, length or None] for each segment, bytes for entropy data; None if unparseable."""
    pieces, i, n = [], 2, len(data)
    while i + 1 < n:
        if data[i] != 0xFF:  # bytes after EOI, or junk: kept as they are
            pieces.append(data[i:])
            return pieces
        marker = data[i + 1]
        if marker in (0xD8, 0xD9, 0x01) or 0xD0 <= marker <= 0xD7:
            pieces.append([marker, None, None])
            i += 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        pieces.append([marker, data[i + 4:i + 2 + length], None])
        i += 2 + max(2, length)
        if marker == 0xDA:
            m = _NEXT_MARKER.search(data, i)
            end = m.start() if m else n
            pieces.append(data[i:end])
            i = end
    return pieces


def join_jpeg(pieces: list) -> bytes:
    out = bytearray(b"\xff\xd8")
    for p in pieces:
        if isinstance(p, (bytes, bytearray)):
            out += p
        elif p[1] is None:
            out += bytes([0xFF, p[0]])
        else:
            out += fj.segment(p[0], bytes(p[1]), p[2])
    return bytes(out)


def _segments(pieces: list, markers=None) -> list:
    return [p for p in pieces if isinstance(p, list) and p[1] is not None and (markers is None or p[0] in markers)]


def _pick(fdp, options):
    return options[fdp.ConsumeIntInRange(0, len(options) - 1)]


def _set(payload: bytes, offset: int, value: bytes) -> bytes:
    payload = bytes(payload) + bytes(max(0, offset + len(value) - len(payload)))
    return payload[:offset] + value + payload[offset + len(value):]


def _new_segment(fdp) -> list:
    kind = fdp.ConsumeIntInRange(0, 8)
    w, h = _pick(fdp, _SIZES), _pick(fdp, _SIZES)
    comps = [(i + 1, fdp.ConsumeIntInRange(0, 4), fdp.ConsumeIntInRange(0, 4), fdp.ConsumeIntInRange(0, 4))
             for i in range(fdp.ConsumeIntInRange(0, 4))]
    raw = fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 64))
    if kind == 0:
        counts = [fdp.ConsumeIntInRange(0, 3) for _ in range(16)]
        seg = fj.dht(fdp.ConsumeIntInRange(0, 3), fdp.ConsumeIntInRange(0, 5), counts, raw[:sum(counts)])
    elif kind == 1:
        seg = fj.dqt(fdp.ConsumeIntInRange(0, 5), fdp.ConsumeBool(), fdp.ConsumeIntInRange(0, 255))
    elif kind == 2:
        seg = fj.dri(fdp.ConsumeIntInRange(0, 65535))
    elif kind == 3:
        seg = fj.dac(((fdp.ConsumeIntInRange(0, 1), fdp.ConsumeIntInRange(0, 3), fdp.ConsumeIntInRange(0, 255)),))
    elif kind == 4:
        seg = fj.dhp(w, h, comps, _pick(fdp, (8, 12, 16)))
    elif kind == 5:
        seg = fj.sof(0xC0 + fdp.ConsumeIntInRange(0, 15), w, h, comps, _pick(fdp, (8, 12, 16, 2)))
    elif kind == 6:
        seg = fj.sos([(c, fdp.ConsumeIntInRange(0, 3), fdp.ConsumeIntInRange(0, 3)) for c, *_ in comps],
                     fdp.ConsumeIntInRange(0, 64), fdp.ConsumeIntInRange(0, 64), fdp.ConsumeIntInRange(0, 15),
                     fdp.ConsumeIntInRange(0, 15))
    else:
        seg = fj.segment(_pick(fdp, (0xFE, 0xE0, 0xE1, 0xE2, 0xEE, 0xDF, 0xC8, 0xF0)), raw)
    return [seg[1], seg[4:], None]


def mutate_jpeg(data: bytes, fdp) -> bytes:
    pieces = split_jpeg(data)
    for _ in range(fdp.ConsumeIntInRange(1, 4)):
        op = fdp.ConsumeIntInRange(0, 11)
        segs = _segments(pieces)
        frames = [s for s in segs if 0xC0 <= s[0] <= 0xCF and s[0] not in (0xC4, 0xC8, 0xCC)] or segs[:1]
        scans = _segments(pieces, {0xDA}) or segs[:1]
        if not segs:
            break
        sof, scan, seg = _pick(fdp, frames), _pick(fdp, scans), _pick(fdp, segs)
        if op == 0:  # frame type byte
            sof[0] = 0xC0 + fdp.ConsumeIntInRange(0, 15)
        elif op == 1:  # precision
            sof[1] = _set(sof[1], 0, bytes([_pick(fdp, (8, 12, 16, 0, 2, 255))]))
        elif op == 2:  # size
            sof[1] = _set(sof[1], 1 + 2 * fdp.ConsumeIntInRange(0, 1), struct.pack(">H", _pick(fdp, _SIZES)))
        elif op == 3:  # component count (the list kept or resized)
            n = fdp.ConsumeIntInRange(0, 6)
            body = bytes(sof[1][:6]) + b"".join(bytes([i + 1, 0x11, 0]) for i in range(n))
            sof[1] = _set(body, 5, bytes([n if fdp.ConsumeBool() else fdp.ConsumeIntInRange(0, 255)]))
        elif op == 4:  # one component's sampling factors or quant table
            k = 6 + 3 * fdp.ConsumeIntInRange(0, 3) + fdp.ConsumeIntInRange(1, 2)
            sof[1] = _set(sof[1], k, bytes([fdp.ConsumeIntInRange(0, 255)]))
        elif op == 5:  # scan header byte (Ns, selectors, Ss, Se, Ah/Al)
            scan[1] = _set(scan[1], fdp.ConsumeIntInRange(0, max(0, len(scan[1]) - 1)),
                           bytes([fdp.ConsumeIntInRange(0, 255)]))
        elif op == 6:  # a length field that disagrees with the payload
            seg[2] = _pick(fdp, (0, 1, 2, 3, len(seg[1]) + 1, len(seg[1]) + 3, 65535))
        elif op == 7:  # marker type
            seg[0] = fdp.ConsumeIntInRange(0xC0, 0xFE)
        elif op == 8:  # drop or duplicate a segment
            i = pieces.index(seg)
            if fdp.ConsumeBool():
                del pieces[i]
            else:
                pieces.insert(i, [seg[0], seg[1], seg[2]])
        elif op == 9:  # insert a new segment before a random piece
            pieces.insert(fdp.ConsumeIntInRange(0, len(pieces)), _new_segment(fdp))
        elif op == 10:  # a byte of any segment's payload
            if seg[1]:
                seg[1] = _set(seg[1], fdp.ConsumeIntInRange(0, len(seg[1]) - 1), bytes([fdp.ConsumeIntInRange(0, 255)]))
        else:  # entropy data: cut, or a stray marker inside
            raws = [i for i, p in enumerate(pieces) if isinstance(p, (bytes, bytearray))]
            if raws:
                i = _pick(fdp, raws)
                cut = fdp.ConsumeIntInRange(0, len(pieces[i]))
                marker = bytes([0xFF, _pick(fdp, (0xD0, 0xD3, 0xD9, 0xDA, 0xC4, 0xDD, 0x00, 0x01))])
                pieces[i] = pieces[i][:cut] + (marker + pieces[i][cut:] if fdp.ConsumeBool() else b"")
    return join_jpeg(pieces)


# -- PNG: [type, data, length override, crc override] per chunk ------------------------------------------------

def split_png(data: bytes) -> list:
    chunks, i = [], 8
    while i + 8 <= len(data):
        n = int.from_bytes(data[i:i + 4], "big")
        chunks.append([data[i + 4:i + 8], data[i + 8:i + 8 + n], None, None])
        i += 12 + n
    return chunks


def join_png(chunks: list) -> bytes:
    return fp.SIGNATURE + b"".join(fp.chunk(bytes(k), bytes(d), c, n) for k, d, n, c in chunks)


def mutate_png(data: bytes, fdp) -> bytes:
    chunks = split_png(data)
    for _ in range(fdp.ConsumeIntInRange(1, 4)):
        if not chunks:
            break
        op = fdp.ConsumeIntInRange(0, 8)
        c = _pick(fdp, chunks)
        head = next((x for x in chunks if x[0] == b"IHDR"), c)
        if op == 0:  # IHDR field: width, height, depth, colour type, compression, filter, interlace
            field = fdp.ConsumeIntInRange(0, 6)
            if field < 2:
                value = struct.pack(">I", _pick(fdp, _SIZES + (2**31 - 1, 2**32 - 1)))
            else:
                value = bytes([_pick(fdp, (0, 1, 2, 3, 4, 6, 8, 16, 255))])
            head[1] = _set(head[1], 4 * field if field < 2 else 6 + field, value)
        elif op == 1:  # chunk type
            c[0] = _pick(fdp, _PNG_TYPES) if fdp.ConsumeBool() else fdp.ConsumeBytes(4).ljust(4, b"a")
        elif op == 2:  # length field
            c[2] = _pick(fdp, (0, 1, len(c[1]) + 1, len(c[1]) + 100, 2**31 - 1, 2**32 - 1))
        elif op == 3:  # CRC
            c[3] = fdp.ConsumeIntInRange(0, 2**32 - 1)
        elif op == 4:  # drop, duplicate or move a chunk
            i = chunks.index(c)
            how = fdp.ConsumeIntInRange(0, 2)
            if how == 0:
                del chunks[i]
            elif how == 1:
                chunks.insert(i, list(c))
            else:
                chunks.insert(fdp.ConsumeIntInRange(0, len(chunks)), chunks.pop(i))
        elif op == 5:  # insert a chunk, its data raw or deflated
            payload = fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 256))
            payload = zlib.compress(payload) if fdp.ConsumeBool() else payload
            chunks.insert(fdp.ConsumeIntInRange(0, len(chunks)), [_pick(fdp, _PNG_TYPES), payload, None, None])
        elif op == 6:  # IDAT: a zlib stream of random rows, about the size the header says, more or less
            w, h, depth, ctype = struct.unpack(">IIBB", bytes(head[1][:10]).ljust(10, b"\0"))
            row = (w * fp.CHANNELS.get(ctype, 4) * max(depth, 1) + 7) // 8 + 1
            size = min(2**22, row * min(h, 2**16)) + _pick(fdp, (0, 0, 1, -1, 64, -64, 4096))
            seed = fdp.ConsumeBytes(64) or b"\0"
            raw = (seed * (max(0, size) // len(seed) + 1))[:max(0, size)]
            idats = [x for x in chunks if x[0] == b"IDAT"]
            for x in idats[1:]:
                chunks.remove(x)
            stream = zlib.compress(raw, fdp.ConsumeIntInRange(0, 9))
            (idats[0] if idats else c)[1] = stream
        elif op == 7:  # a byte inside a chunk's data
            if c[1]:
                c[1] = _set(c[1], fdp.ConsumeIntInRange(0, len(c[1]) - 1), bytes([fdp.ConsumeIntInRange(0, 255)]))
        else:  # cut the file's last chunks
            del chunks[fdp.ConsumeIntInRange(1, len(chunks)):]
    return join_png(chunks)


def mutated(data: bytes, seeds: list[bytes]) -> bytes:
    """A seed chosen and edited by the fuzzer's bytes."""
    fdp = atheris.FuzzedDataProvider(data)
    seed = seeds[fdp.ConsumeIntInRange(0, len(seeds) - 1)]
    if seed.startswith(b"\xff\xd8"):
        return mutate_jpeg(seed, fdp)
    if seed.startswith(fp.SIGNATURE):
        return mutate_png(seed, fdp)
    return seed
