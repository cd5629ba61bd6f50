"""The client's local parts: image encoding and the synthetic camera frames used by examples and benchmarks."""

import cv2
import numpy as np
import pytest

from planner_service.client import encode_image, sample_ego_states, sample_images
from planner_service.config import CAMERAS, preset
from planner_service.preprocess import decode_frames
from planner_service.schemas import PlanRequest


def test_an_rgb_array_is_encoded_as_a_jpeg_that_decodes_back_in_rgb_order():
    arr = np.zeros((74, 130, 3), np.uint8)
    arr[..., 0] = 200  # red
    arr[20:50, 30:90] = (10, 180, 40)
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(encode_image(arr), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.abs(back.astype(int) - arr).mean() < 3


def test_bytes_pass_through_and_paths_are_read(tmp_path):
    (tmp_path / "a.jpg").write_bytes(b"\xff\xd8xyz")
    assert encode_image(b"raw") == b"raw"
    assert encode_image(tmp_path / "a.jpg") == encode_image(str(tmp_path / "a.jpg")) == b"\xff\xd8xyz"


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.uint8), np.zeros((4, 4, 3), np.float32),
                                 np.zeros((4, 4, 4), np.uint8)])
def test_arrays_that_are_not_rgb8_are_refused(bad):
    with pytest.raises(ValueError, match="uint8"):
        encode_image(bad)


def test_sample_images_are_a_complete_history_whose_frames_move():
    cfg = preset("tiny")
    images = sample_images(130, 74)
    assert set(images) == {f"{c}_{t}" for c in CAMERAS for t in range(4)}
    mosaics = decode_frames(images, cfg)
    assert mosaics.shape == (4, cfg.view_height, cfg.mosaic_width, 3)
    assert all(np.abs(mosaics[t].astype(int) - mosaics[t + 1]).mean() > 0.1 for t in range(3))
    assert set(sample_images(130, 74, per_frame=False)) == set(CAMERAS)


def test_full_hd_sample_frames_are_camera_sized_jpegs():
    (data,) = sample_images(history=1, cameras=("front",)).values()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (1080, 1920, 3) and 150_000 <= len(data) <= 350_000


def test_sample_ego_states_are_a_valid_request():
    assert len(PlanRequest(ego_states=sample_ego_states()).ego_states) == 4
