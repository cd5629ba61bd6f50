"""Preprocessing: geometry of resize + crop, camera and frame order, the clip's values, and every refusal."""

from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pytest
import torch

from planner_service.config import preset
from planner_service.model.vae import patchify
from planner_service.preprocess import (
    MAX_PIXELS, DecodeLimits, DecodePool, DecodeStopped, InputError, decode_camera_set, decode_frames, decode_view,
    mosaic, reference_clip, reference_patches)

TINY = preset("tiny")  # views 64x32, resize 65x37


def png(rgb: np.ndarray) -> bytes:
    bgr = rgb[..., ::-1] if rgb.ndim == 3 and rgb.shape[2] == 3 else rgb
    return cv2.imencode(".png", np.ascontiguousarray(bgr))[1].tobytes()


def jpeg(rgb: np.ndarray, quality: int = 95) -> bytes:
    bgr = rgb[..., ::-1] if rgb.ndim == 3 else rgb  # 2-D: grayscale
    return cv2.imencode(".jpg", np.ascontiguousarray(bgr), [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def solid(color, w=TINY.resize_width, h=TINY.resize_height) -> np.ndarray:
    return np.broadcast_to(np.array(color, np.uint8), (h, w, 3)).copy()


def scene(w: int, h: int, seed: int = 0) -> np.ndarray:
    """A smooth image with a few hard edges, like a camera frame at low resolution."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / max(w, h)
    img = np.stack([200 * x + 30, 150 * y + 50, 100 + 80 * np.sin(6 * x + 3 * y)], -1)
    for _ in range(6):
        x0, y0 = int(rng.uniform(0, w * 0.8)), int(rng.uniform(0, h * 0.8))
        img[y0:y0 + h // 6, x0:x0 + w // 6] = rng.uniform(0, 255, 3)
    return np.clip(img, 0, 255).astype(np.uint8)


def camera_colors(cfg, t=0):
    return {c: (40 * i + 10, 200 - 30 * t, 17 * i + 40 * t) for i, c in enumerate(cfg.cameras)}


# -- geometry -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, block, grid", [
    ("tiny", 10, (65, 37)),   # 16:9-ish: exactly the resize size
    ("tiny", 10, (65, 49)),   # taller: cover by width, crop rows
    ("tiny", 10, (130, 37)),  # wider: cover by height, crop columns
    ("demo", 2, (455, 256)),  # the real sizes
    ("demo", 2, (455, 350)),
])
def test_resize_to_cover_then_center_crop_puts_each_source_block_where_expected(name, block, grid):
    # Every block x block source cell has a color that encodes its (row, col) in the resized image;
    # resizing by exactly `block` maps each cell onto one pixel, so the crop offset is read off every pixel.
    cfg = preset(name)
    gw, gh = grid
    rows, cols = np.mgrid[0:gh, 0:gw]
    cells = np.stack([cols % 256, rows % 256, (cols // 256) * 64 + 7], -1).astype(np.uint8)
    src = np.repeat(np.repeat(cells, block, 0), block, 1)
    out = decode_view(png(src), cfg, fast=True)
    assert out.shape == (cfg.view_height, cfg.view_width, 3) and out.dtype == np.uint8
    y0, x0 = (gh - cfg.view_height) // 2, (gw - cfg.view_width) // 2
    np.testing.assert_array_equal(out, cells[y0:y0 + cfg.view_height, x0:x0 + cfg.view_width])


def test_output_is_rgb_not_bgr():
    out = decode_view(png(solid((255, 0, 0))), TINY)
    assert (out[..., 0] == 255).all() and (out[..., 1:] == 0).all()


# -- order ----------------------------------------------------------------------------------------------------

def test_camera_set_mosaic_follows_config_camera_order_not_mapping_order():
    colors = camera_colors(TINY)
    images = {c: png(solid(colors[c])) for c in reversed(TINY.cameras)}
    out = decode_camera_set(images, TINY, frame=3)
    assert out.shape == (TINY.view_height, TINY.mosaic_width, 3)
    for i, c in enumerate(TINY.cameras):
        assert (out[:, i * TINY.view_width:(i + 1) * TINY.view_width] == colors[c]).all(), c


def test_decode_frames_puts_frame_t_camera_i_at_its_slot():
    images = {f"{c}_{t}": png(solid(camera_colors(TINY, t)[c])) for t in range(TINY.history) for c in TINY.cameras}
    out = decode_frames(dict(reversed(list(images.items()))), TINY)
    assert out.shape == (TINY.history, TINY.view_height, TINY.mosaic_width, 3)
    for t in range(TINY.history):
        for i, c in enumerate(TINY.cameras):
            assert (out[t, :, i * TINY.view_width:(i + 1) * TINY.view_width] == camera_colors(TINY, t)[c]).all()


def test_mosaic_concatenates_views_left_to_right():
    views = [solid((i, i, i), 4, 2) for i in range(6)]
    out = mosaic(views)
    assert out.shape == (2, 24, 3)
    assert [int(out[0, 4 * i, 0]) for i in range(6)] == list(range(6))
    with pytest.raises(ValueError, match="view 1"):
        mosaic([solid((0, 0, 0), 4, 2), solid((0, 0, 0), 5, 2)])


def test_threaded_decode_equals_serial_decode():
    images = {f"{c}_{t}": jpeg(scene(130, 74, seed=7 * t + i))
              for t in range(TINY.history) for i, c in enumerate(TINY.cameras)}
    serial = np.stack([mosaic([decode_view(images[f"{c}_{t}"], TINY) for c in TINY.cameras])
                       for t in range(TINY.history)])
    np.testing.assert_array_equal(decode_frames(images, TINY), serial)
    with ThreadPoolExecutor(4) as pool:
        np.testing.assert_array_equal(decode_frames(images, TINY, pool=pool), serial)


# -- fast path ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, size", [("tiny", (520, 296)), ("tiny", (300, 160)), ("demo", (1280, 720))])
def test_reduced_jpeg_decode_is_close_to_full_decode(name, size):
    cfg = preset(name)
    data = jpeg(scene(*size), quality=90)
    fast, full = decode_view(data, cfg, fast=True), decode_view(data, cfg, fast=False)
    diff = np.abs(fast.astype(int) - full)
    assert diff.any(), "fast path should decode at a reduced scale here"
    assert diff.mean() < 1.5 and diff.max() < 48, (diff.mean(), diff.max())


def test_fast_flag_changes_nothing_for_png_or_when_no_reduction_covers():
    data = png(scene(120, 70))
    np.testing.assert_array_equal(decode_view(data, TINY, fast=True), decode_view(data, TINY, fast=False))
    data = jpeg(scene(120, 70))  # half size would be 60x35 < 65x37
    np.testing.assert_array_equal(decode_view(data, TINY, fast=True), decode_view(data, TINY, fast=False))


# -- conversions ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("encode", [png, jpeg])
def test_grayscale_is_replicated_to_three_channels(encode):
    gray = np.tile(np.linspace(0, 255, 65).astype(np.uint8), (37, 1))
    out = decode_view(encode(gray), TINY).astype(int)
    assert (out[..., 0] == out[..., 1]).all() and (out[..., 1] == out[..., 2]).all()
    assert out[..., 0].max() - out[..., 0].min() > 200


def test_rgba_drops_alpha_and_keeps_color():
    bgra = np.zeros((37, 65, 4), np.uint8)
    bgra[...] = (30, 60, 90, 0)  # fully transparent: color must survive unchanged
    out = decode_view(cv2.imencode(".png", bgra)[1].tobytes(), TINY)
    assert (out == (90, 60, 30)).all()


def test_16bit_png_is_rounded_to_8bit_not_truncated():
    k = np.array([0, 10, 100, 254, 255])
    v16 = np.minimum(257 * k + 200, 65535).astype(np.uint16)  # v / 257 = k + 0.78, truncation (v >> 8) gives k
    expect = np.rint(v16 / 257).astype(np.uint8)
    assert (expect != (v16 >> 8)).any()
    img = np.repeat(np.repeat(v16[None, :, None], 3, 2), 37, 0)  # (37, 5, 3) columns of constant value
    img = np.repeat(img, 13, 1)  # (37, 65, 3): already the resize size, so only the crop (rows 2..33) applies
    out = decode_view(cv2.imencode(".png", img)[1].tobytes(), TINY)
    np.testing.assert_array_equal(out[0, [6, 19, 32, 45, 58], 0], expect)


# -- the reference clip ---------------------------------------------------------------------------------------

def test_reference_clip_repeats_the_oldest_frame_then_keeps_order():
    m = np.zeros((2, 4, 3, 5, 3), np.uint8)  # (B, T, H, W, 3)
    for t in range(4):
        m[:, t] = 10 * t + 1
    m[1] += 100
    clip = reference_clip(m)
    assert clip.shape == (2, 3, 5, 3, 5) and clip.dtype == torch.float32
    values = clip[:, 0, :, 0, 0] * 127.5 + 127.5  # back to 8-bit units per clip frame
    torch.testing.assert_close(values, torch.tensor([[1., 1, 11, 21, 31], [101, 101, 111, 121, 131]]))


def test_reference_clip_maps_channels_and_is_exact_at_the_ends():
    m = np.zeros((1, 16, 16, 3), np.uint8)  # (T, H, W, 3), every value 0..255 once per channel
    m[0, ..., 0] = np.arange(256).reshape(16, 16)
    m[0, ..., 1] = 255 - m[0, ..., 0]
    clip = reference_clip(torch.from_numpy(m))
    assert clip.shape == (3, 2, 16, 16)
    r = clip[0, 1].flatten()
    assert r[0].item() == -1.0 and r[255].item() == 1.0
    assert clip.min().item() == -1.0 and clip.max().item() == 1.0
    torch.testing.assert_close(r.double(), torch.arange(256, dtype=torch.float64) / 127.5 - 1, atol=1e-7, rtol=0)
    torch.testing.assert_close(clip[1, 1], -clip[0, 1], atol=1e-6, rtol=0)
    assert (clip[2] == -1).all()


def test_reference_clip_refuses_float_or_channel_first_input():
    with pytest.raises(ValueError, match="uint8"):
        reference_clip(np.zeros((4, 8, 8, 3), np.float32))
    with pytest.raises(ValueError, match="uint8"):
        reference_clip(np.zeros((4, 3, 8, 8), np.uint8))


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
def test_reference_patches_are_the_patchified_reference_clip_bitwise_in_the_encoders_layout(dtype):
    m = np.random.default_rng(0).integers(0, 256, (2, 4, 32, 96, 3), dtype=np.uint8)  # every byte value occurs
    m[0, 0, :16, :16] = np.arange(256, dtype=np.uint8).reshape(16, 16, 1)
    got = reference_patches(m, dtype)
    want = patchify(reference_clip(m)).to(dtype)  # (B, 12, 1 + T, H/2, W/2)
    assert got.shape == want.shape == (2, 12, 5, 16, 48) and got.dtype == dtype
    assert torch.equal(got, want)
    assert got.is_contiguous(memory_format=torch.channels_last_3d)


def test_reference_patches_refuse_float_input_and_odd_sizes():
    with pytest.raises(ValueError, match="uint8"):
        reference_patches(np.zeros((1, 4, 8, 8, 3), np.float32), torch.float32)
    with pytest.raises(ValueError, match="even"):
        reference_patches(np.zeros((1, 4, 7, 8, 3), np.uint8), torch.float32)


# -- refusals -------------------------------------------------------------------------------------------------

def refused(code, fn, camera="front", frame=2):
    with pytest.raises(InputError) as e:
        fn()
    err = e.value
    assert (err.code, err.camera, err.frame) == (code, camera, frame), str(err)
    for name in (camera, frame):
        if name is not None:
            assert str(name) in str(err)
    return err


@pytest.mark.parametrize("data, code", [
    (b"", "empty_image"),
    ("not bytes", "bad_image_type"),
    (b"GIF89a" + bytes(40), "unsupported_format"),
    (b"\xff\xd8" + bytes(100), "undecodable"),
    (png(solid((1, 2, 3)))[:60], "undecodable"),
])
def test_broken_bytes_are_refused_naming_camera_and_frame(data, code):
    refused(code, lambda: decode_view(data, TINY, camera="front", frame=2))


def test_truncated_jpeg_is_refused():
    data = jpeg(scene(130, 74))
    refused("undecodable", lambda: decode_view(data[: len(data) * 2 // 3], TINY, camera="front", frame=2))


@pytest.mark.parametrize("size", [(64, 37), (65, 36), (40, 20)])
def test_image_smaller_than_resize_size_is_refused(size):
    err = refused("image_too_small", lambda: decode_view(png(solid((9, 9, 9), *size)), TINY, "front", 2))
    assert "65x37" in str(err)


def test_decompression_bomb_is_refused_from_the_header():
    # Headers claiming 10000 x 10000 pixels; the pixel data is never read.
    big_png = bytearray(png(solid((0, 0, 0))))
    big_png[16:24] = (10000).to_bytes(4, "big") * 2
    big_jpeg = bytearray(jpeg(solid((0, 0, 0))))
    sof = big_jpeg.index(b"\xff\xc0")
    big_jpeg[sof + 5:sof + 9] = (10000).to_bytes(2, "big") * 2
    assert 10000 * 10000 > MAX_PIXELS
    for data in (bytes(big_png), bytes(big_jpeg)):
        refused("image_too_large", lambda: decode_view(data, TINY, camera="front", frame=2))


def test_camera_set_refuses_missing_and_unknown_cameras():
    images = {c: png(solid((5, 5, 5))) for c in TINY.cameras}
    refused("missing_image", lambda: decode_camera_set({k: v for k, v in images.items() if k != "rear"}, TINY,
                                                          frame=1), camera="rear", frame=1)
    refused("unknown_image", lambda: decode_camera_set({**images, "roof": images["front"]}, TINY, frame=1),
            camera=None, frame=1)


def test_decode_frames_refuses_missing_unknown_and_out_of_range_keys():
    images = {f"{c}_{t}": png(solid((5, 5, 5))) for t in range(TINY.history) for c in TINY.cameras}
    refused("missing_image", lambda: decode_frames({k: v for k, v in images.items() if k != "rear_3"}, TINY),
            camera="rear", frame=3)
    refused("unknown_image", lambda: decode_frames({**images, "front_4": b"x"}, TINY), camera="front", frame=4)
    err = refused("unknown_image", lambda: decode_frames({**images, "roof_0": b"x"}, TINY), camera=None, frame=None)
    assert "roof_0" in str(err)


def test_one_bad_image_among_many_is_reported_with_its_camera_and_frame():
    images = {f"{c}_{t}": png(solid((5, 5, 5))) for t in range(TINY.history) for c in TINY.cameras}
    images["front_right_2"] = b"\xff\xd8\xff\xe0garbage"
    refused("undecodable", lambda: decode_frames(images, TINY), camera="front_right", frame=2)


# -- cost budget and corrupt data -----------------------------------------------------------------------------

def png_header_only(w: int, h: int, depth: int, color_type: int) -> bytes:
    """A PNG whose IHDR claims w x h at `depth` bits, followed by garbage: decoding it would fail as undecodable,
    so a refusal naming its size proves it was refused from the header alone."""
    import zlib

    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([depth, color_type, 0, 0, 0])
    chunk = lambda kind, data: (len(data).to_bytes(4, "big") + kind + data  # noqa: E731
                                + zlib.crc32(kind + data).to_bytes(4, "big"))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"garbage") + chunk(b"IEND", b"")


def corrupt_entropy(data: bytes, seed: int = 0) -> bytes:
    """Overwrite bytes inside the entropy-coded scan (markers kept, so the file still parses and OpenCV decodes it)."""
    out = bytearray(data)
    sos = data.index(b"\xff\xda")
    rng = np.random.default_rng(seed)
    for i in rng.integers(sos + 40, len(data) - 10, 40):
        if out[i] != 0xFF and out[i - 1] != 0xFF:
            out[i] = int(rng.integers(0, 255)) & 0x7F
    return bytes(out)


@pytest.mark.parametrize("fast", [True, False])
def test_a_jpeg_with_corrupt_entropy_data_is_refused_not_planned_on(fast):
    data = corrupt_entropy(jpeg(scene(520, 296), quality=90))
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) is not None  # OpenCV patches the blocks
    err = refused("undecodable", lambda: decode_view(data, TINY, camera="front", frame=2, fast=fast))
    assert "corrupt" in str(err).lower()


def test_a_16bit_png_bomb_is_refused_from_its_header_by_decoded_bytes_not_pixels():
    bomb = png_header_only(8192, 8192, 16, 2)  # 8192^2 <= MAX_PIXELS, but 402 MB to decode
    assert 8192 * 8192 <= MAX_PIXELS
    err = refused("image_too_large", lambda: decode_view(bomb, TINY, camera="front", frame=2))
    assert "16 bit" in str(err) and "603,992,451" in str(err)  # 402 MB decoded + its 8-bit copy + the resize
    ok = png_header_only(1920, 1080, 8, 2)  # within budget: gets as far as decoding, which fails
    refused("undecodable", lambda: decode_view(ok, TINY, camera="front", frame=2))


def test_a_progressive_jpeg_counts_its_whole_image_coefficient_buffer():
    data = bytearray(cv2.imencode(".jpg", scene(130, 74)[..., ::-1].copy(), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1])
    sof = data.index(b"\xff\xc2")
    data[sof + 5:sof + 9] = (6000).to_bytes(2, "big") * 2  # 6000 x 6000 4:2:0: 54 M coefficients x 2 bytes
    refused("image_too_large", lambda: decode_view(bytes(data), TINY, camera="front", frame=2))


def test_the_request_budget_sums_every_image_before_any_is_decoded():
    images = {f"{c}_{t}": png(scene(130, 74, seed=t)) for t in range(TINY.history) for c in TINY.cameras}
    per_image = 130 * 74 * 3 + TINY.resize_width * TINY.resize_height * 3  # decoded + resized (a 16:9 image)
    with pytest.raises(InputError) as e:
        decode_frames(images, TINY, limits=DecodeLimits(max_image_bytes=per_image, max_request_bytes=per_image * 23))
    assert e.value.code == "image_too_large" and "per-request" in str(e.value)
    refused("image_too_large", lambda: decode_frames(images, TINY, limits=DecodeLimits(per_image - 1, 10 * 2**20)),
            camera=TINY.cameras[0], frame=0)
    assert decode_frames(images, TINY, limits=DecodeLimits(per_image, per_image * 24)).shape[0] == TINY.history


def test_decode_stops_before_the_next_image_once_the_request_is_not_wanted():
    images = {f"{c}_{t}": jpeg(scene(130, 74, seed=t)) for t in range(TINY.history) for c in TINY.cameras}
    answers = []

    def stop():
        answers.append(len(answers) >= 2)  # wanted for the first two images only
        return answers[-1]

    with ThreadPoolExecutor(1) as pool, pytest.raises(DecodeStopped):
        decode_frames(images, TINY, pool=pool, stop=stop)
    assert answers.count(False) == 2  # two images decoded; every later one stopped before its decode


def test_decode_pool_backlog_is_bounded_and_a_waiting_request_gives_up_when_stopped():
    import threading


    pool = DecodePool(threads=2, max_pending=24)
    images = {f"{c}_{t}": jpeg(scene(130, 74, seed=t)) for t in range(TINY.history) for c in TINY.cameras}
    with pool.admit(24):  # another request holds the whole backlog
        assert pool.pending == 24
        with pytest.raises(DecodeStopped):
            decode_frames(images, TINY, pool=pool, stop=lambda: True)
        done = threading.Event()
        waiter = threading.Thread(target=lambda: (decode_frames(images, TINY, pool=pool), done.set()))
        waiter.start()
        assert not done.wait(0.2)  # waits for room, never queues past the bound
    waiter.join(10)
    assert done.is_set() and pool.pending == 0
    pool.shutdown()
