"""Video helpers: encoding, decoding a time range, PSNR."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_demos import smooth_frames
from mapvla.data.lerobot import DatasetError, VideoConfig, decode_video, encode_video, psnr


def test_encode_decode_video_helpers(tmp_path):
    frames = smooth_frames(12, 48, 0, 0.5)
    encode_video(frames, tmp_path / "v.mp4", fps=20, config=VideoConfig(crf=0))
    back = decode_video(tmp_path / "v.mp4")
    assert back.shape == frames.shape and psnr(back, frames) > 40
    part = decode_video(tmp_path / "v.mp4", start_s=0.25, end_s=0.45)
    np.testing.assert_array_equal(part, back[5:9])
    assert psnr(frames, frames) == float("inf")


def test_encoder_input_errors(tmp_path):
    with pytest.raises(DatasetError, match="even image sides"):
        encode_video(np.zeros((2, 7, 8, 3), np.uint8), tmp_path / "odd.mp4")
    with pytest.raises(DatasetError, match=r"frames must be non-empty \(T, H, W, 3\) uint8"):
        encode_video(np.zeros((2, 8, 8, 3), np.float32), tmp_path / "float.mp4")
    with pytest.raises(DatasetError, match="cannot open video"):
        decode_video(tmp_path / "none.mp4")


def test_decoder_scales_on_request(tmp_path):
    frames = smooth_frames(4, 32, 1, 0.2)
    encode_video(frames, tmp_path / "v.mp4")
    assert decode_video(tmp_path / "v.mp4", size=(16, 8)).shape == (4, 16, 8, 3)
