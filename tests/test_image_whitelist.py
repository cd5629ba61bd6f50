"""The decoders' whitelist: what a client may send is decided from the header, before any decoder runs, and the
work and memory a file costs are bounded by what its header says (image_headers.py)."""

import resource
import subprocess
import sys
import textwrap
import time
import zlib

import cv2
import numpy as np
import pytest

from fuzz import forge_jpeg as fj
from planner_service.config import preset
from planner_service.image_headers import read_header
from planner_service.preprocess import DEFAULT_LIMITS, DecodePool, InputError, _header, decode_frames, decode_view

TINY = preset("tiny")  # resize 65x37
DEMO = preset("demo")  # resize 455x256, as the embedded default


def refused(code: str, data: bytes, cfg=TINY) -> InputError:
    with pytest.raises(InputError) as e:
        decode_view(data, cfg, camera="rear", frame=1)
    assert e.value.code == code, str(e.value)
    assert e.value.camera == "rear" and e.value.frame == 1 and "camera 'rear', frame 1" in str(e.value)
    return e.value


def chunk(kind: bytes, data: bytes) -> bytes:
    return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")


def png_file(w: int, h: int, rows: bytes, extra_chunks: bytes = b"", color: int = 2, depth: int = 8) -> bytes:
    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([depth, color, 0, 0, 0])
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + extra_chunks + chunk(b"IDAT", rows) + chunk(b"IEND", b"")


def flat_rows(w: int, h: int, extra_zeros: int = 0) -> bytes:
    """The zlib stream of a flat RGB image (filter 0 rows), followed inside the same stream by `extra_zeros` (in
    MiB steps): each MiB of zeros after a full flush compresses to the same ~1 KB, so gigabytes are written in
    milliseconds; the stream ends with an empty final block and the Adler-32 of everything, so it is valid."""
    raw = bytes(h * (1 + 3 * w))
    z = zlib.compressobj(9)
    parts, adler = [z.compress(raw), z.flush(zlib.Z_FULL_FLUSH)], zlib.adler32(raw)
    if extra_zeros:
        block = bytes(1 << 20)
        parts.append((z.compress(block) + z.flush(zlib.Z_FULL_FLUSH)) * (extra_zeros >> 20))
        for _ in range(extra_zeros >> 20):
            adler = zlib.adler32(block, adler)
    return b"".join(parts) + b"\x03\x00" + adler.to_bytes(4, "big")  # final fixed-Huffman block: only its EOB


def test_the_forged_zlib_streams_are_valid():
    for extra in (0, 3 << 20):
        assert len(zlib.decompress(flat_rows(20, 10, extra))) == 10 * 61 + extra


@pytest.mark.parametrize("mode", ["baseline", "progressive", "multiscan"])
@pytest.mark.parametrize("sampling", ["444", "420", "422"])
def test_whitelisted_jpegs_decode_to_their_flat_gray(mode, sampling):
    view = decode_view(fj.jpeg(130, 74, mode=mode, sampling=sampling, restart=3), TINY)
    assert view.shape == (TINY.view_height, TINY.view_width, 3) and np.all(np.abs(view.astype(int) - 128) <= 1)


def test_extended_and_grayscale_jpegs_decode():
    for data in (fj.jpeg(130, 74, sof_type=0xC1), fj.jpeg(130, 74, components=1), fj.jpeg(130, 74, comments=50)):
        assert np.all(np.abs(decode_view(data, TINY).astype(int) - 128) <= 1)


@pytest.mark.parametrize("kind", [0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF])
def test_every_frame_type_off_the_whitelist_is_refused_before_decoding(kind):
    err = refused("unsupported_format", fj.jpeg(130, 74, sof_type=kind))
    assert f"0x{kind:02X}" in str(err)


@pytest.mark.parametrize("mode, words", [("lossless", "lossless"), ("arithmetic", "arithmetic"),
                                         ("hierarchical", "hierarchical")])
def test_lossless_arithmetic_and_hierarchical_files_are_refused_by_name(mode, words):
    assert words in str(refused("unsupported_format", fj.jpeg(1920, 1080, mode=mode)))


def test_12_bit_and_cmyk_jpegs_and_odd_sampling_are_refused():
    assert "12-bit" in str(refused("unsupported_format", fj.jpeg(130, 74, precision=12)))
    assert "4 colour components" in str(refused("unsupported_format", fj.jpeg(130, 74, components=4,
                                                                              adobe_transform=2)))
    odd = bytearray(fj.jpeg(130, 74, sampling="444"))
    sof = odd.index(b"\xff\xc0")
    odd[sof + 11] = 0x31  # luma 3x1
    assert "sampling" in str(refused("unsupported_format", bytes(odd)))


def test_data_after_the_end_of_image_and_truncated_files_are_refused():
    assert "after its end-of-image" in str(refused("unsupported_format", fj.jpeg(130, 74, trailing=b"MPF!" * 10)))
    refused("undecodable", fj.jpeg(130, 74, eoi_marker=False))
    refused("undecodable", fj.truncated(fj.jpeg(130, 74), 0.3))


def test_a_multiscan_baseline_jpeg_counts_its_coefficient_buffer():
    """One scan per component makes libjpeg keep the whole image's coefficients, as progressive files do: an
    8192x8192 one is 0.79 MB and takes ~400 MB to decode, so it is refused from its header."""
    data = fj.jpeg(8192, 8192, mode="multiscan")
    assert len(data) < 1_000_000
    err = refused("image_too_large", data)
    assert "progressive or multi-scan" in str(err)
    single = read_header(fj.jpeg(8192, 8192), None, None, lambda w, h: (455, 256), True, 2**40)
    multi = read_header(data, None, None, lambda w, h: (455, 256), True, 2**40)
    assert multi.decoded_bytes - single.decoded_bytes == 8192 * 8192 * 3 // 2 * 2  # 4:2:0 blocks x 128 bytes / 64


def test_marker_walk_is_bounded_in_segments_and_scans():
    t0 = time.process_time()
    err = refused("unsupported_format", fj.many_comments(130, 74, 1_900_000))  # 7.6 MB of empty COM segments
    assert "marker segments" in str(err) and time.process_time() - t0 < 1.0  # hang guard; refused at segment 1025
    scans = bytearray(fj.jpeg(130, 74, mode="progressive"))
    sos = scans.index(b"\xff\xda", scans.index(b"\xff\xda") + 2)  # the first AC scan: repeat it 70 times
    eoi = len(scans) - 2
    many = bytes(scans[:eoi] + scans[sos:eoi] * 70 + scans[eoi:])
    assert "scans" in str(refused("unsupported_format", many))


def test_entropy_data_of_stuffed_bytes_is_skipped_at_c_speed():
    data = fj.jpeg(130, 74)
    sos_end = data.index(b"\xff\xda") + 2 + int.from_bytes(data[data.index(b"\xff\xda") + 2:][:2], "big")
    stuffed = data[:sos_end] + b"\xff\x00" * 4_000_000 + b"\xff\xd9"  # 8 MB that a Python byte loop would walk
    t0 = time.process_time()
    head = _header(stuffed, TINY, None, None, True, DEFAULT_LIMITS)
    assert head.width == 130 and time.process_time() - t0 < 1.0  # hang guard (~30 ms here)


def test_png_image_data_that_inflates_past_its_rows_is_refused_after_bounded_work():
    bomb = png_file(1920, 1080, flat_rows(1920, 1080, extra_zeros=2 << 30))  # 2 GB of zeros after the rows
    assert len(bomb) < 3_000_000
    t0 = time.process_time()
    err = refused("unsupported_format", bomb, DEMO)
    assert "inflates to more than" in str(err)
    assert time.process_time() - t0 < 1.0  # hang guard: libpng inflated all 2 GB (~6 s); this stops at 6 MB


def test_png_data_after_the_stream_or_after_iend_and_unknown_critical_chunks_are_refused():
    rows = flat_rows(130, 74)
    assert np.all(decode_view(png_file(130, 74, rows), TINY) == 0)
    after = png_file(130, 74, rows + b"\x00" * 100)
    assert "after the end of its image data" in str(refused("unsupported_format", after))
    assert "after its IEND" in str(refused("unsupported_format", png_file(130, 74, rows) + b"junk"))
    assert "critical chunk" in str(refused("unsupported_format", png_file(130, 74, rows, chunk(b"ABCD", b"x"))))
    assert "animated" in str(refused("unsupported_format", png_file(130, 74, rows, chunk(b"acTL", bytes(8)))))
    refused("undecodable", png_file(130, 74, flat_rows(130, 73)))  # one row short
    refused("undecodable", png_file(130, 74, rows[:-8]))  # the stream's end cut off


def test_an_rgba_png_is_budgeted_with_its_bgr_copy():
    rgba = cv2.imencode(".png", np.zeros((2000, 1700, 4), np.uint8))[1].tobytes()
    head = _header(rgba, DEMO, None, None, True, DEFAULT_LIMITS)
    assert head.decoded_bytes >= 2000 * 1700 * (4 + 3)
    bomb = cv2.imencode(".png", np.zeros((3400, 3400, 4), np.uint8))[1].tobytes()  # ~45 KB, 46 MB + 35 MB
    assert len(bomb) < 100_000 and "4 channels" in str(refused("image_too_large", bomb, DEMO))


def test_the_decode_pool_holds_decode_memory_across_requests():
    """Images decoding at once never hold more than max_decoded_bytes together (one image alone always fits)."""
    import threading

    pool = DecodePool(4, 48, max_decoded_bytes=100)
    peak, held, lock = [0], [0], threading.Lock()

    def one(n):
        with pool.decoding(n):
            with lock:
                held[0] += n
                peak[0] = max(peak[0], held[0])
            time.sleep(0.01)
            with lock:
                held[0] -= n

    list(pool.map(one, [60] * 8 + [150]))
    pool.shutdown()
    assert peak[0] <= 150 and held[0] == 0


def test_decode_frames_with_a_lossless_image_names_it_and_decodes_nothing():
    images = {f"{c}_{t}": fj.jpeg(130, 74) for t in range(TINY.history) for c in TINY.cameras}
    images[f"{TINY.cameras[2]}_3"] = fj.jpeg(130, 74, mode="lossless")
    with pytest.raises(InputError) as e:
        decode_frames(images, TINY)
    assert e.value.code == "unsupported_format" and (e.value.camera, e.value.frame) == (TINY.cameras[2], 3)


def test_refusals_cost_little_memory_in_a_fresh_process():
    """Peak RSS of refusing the worst headers (multi-scan 8192^2, 2 GB PNG bomb, 1.9 M segments) stays near
    the process's own: nothing is allocated from what the header claims."""
    code = textwrap.dedent("""
        import resource, sys, zlib
        sys.path[:0] = sys.argv[1:]
        from fuzz import forge_jpeg as fj
        from test_image_whitelist import png_file, flat_rows
        from planner_service.config import preset
        from planner_service.preprocess import InputError, decode_view
        cfg = preset("demo")
        files = [fj.jpeg(8192, 8192, mode="multiscan"), fj.many_comments(455, 256),
                 png_file(1920, 1080, flat_rows(1920, 1080, extra_zeros=1 << 30)),
                 fj.jpeg(1920, 1080, mode="lossless", jfif_app=False, adobe_transform=0)]
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        for data in files:
            try:
                decode_view(data, cfg)
            except InputError:
                pass
            else:
                raise SystemExit("not refused")
        print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) // 1024)
    """)
    out = subprocess.run([sys.executable, "-c", code, ".", "tests"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.strip()) < 100  # MB above the process after building the files
