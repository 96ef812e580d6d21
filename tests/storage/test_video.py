"""Stored camera video: the pictures a reader gets are the ones any FFmpeg decoder shows, in either
pixel format a compacted episode may hold."""

from __future__ import annotations

from fractions import Fraction

import av
import numpy as np

from storage.video import ENCODER, PIX_FMT, VideoEncoder, VideoStream, psnr_db


def _images(n: int = 20, h: int = 48, w: int = 64) -> np.ndarray:
    """Smooth shading with a moving square: what a camera sees, small enough to be quick."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    out = np.empty((n, h, w, 3), np.uint8)
    for i in range(n):
        img = np.stack([40 + 150 * x / w, 60 + 120 * y / h, 200 - 90 * (x + y) / (w + h)], -1)
        img[10:22, 2 + 2 * i:14 + 2 * i] = (220, 30, 40)
        out[i] = img.astype(np.uint8)
    return out


def _decoded_by_ffmpeg(path) -> list[np.ndarray]:
    with av.open(str(path)) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]


def test_stored_pictures_read_as_ffmpeg_decodes_them(tmp_path):
    images = _images()
    encoder = VideoEncoder(tmp_path / "cam.mp4", 48, 64, fps=15)
    for image in images:
        encoder.add(image)
    encoder.close()
    stream = VideoStream(tmp_path / "cam.mp4")
    assert stream.pix_fmt == PIX_FMT == "yuv444p"
    shown = _decoded_by_ffmpeg(tmp_path / "cam.mp4")
    for k in (13, 2, 19, 0, 7):  # random access: from a keyframe or straight on
        got = stream.image(k)
        assert np.abs(got.astype(np.int16) - shown[k]).max() <= 1, k  # OpenCV's conversion, not libswscale's
        assert psnr_db(got, images[k]) >= 35.0, k


def test_a_video_written_in_4_2_0_still_reads_exactly(tmp_path):
    """Episodes compacted before the store kept full chroma hold 4:2:0 files."""
    path = tmp_path / "old.mp4"
    with av.open(str(path), "w") as container:
        stream = container.add_stream(ENCODER, rate=15, options={"crf": "17", "g": "16", "bf": "0"})
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for k, image in enumerate(_images()):
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts, frame.time_base = k, Fraction(1, 15)
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode(None):
            container.mux(packet)
    video = VideoStream(path)
    assert video.pix_fmt == "yuv420p"
    shown = _decoded_by_ffmpeg(path)
    assert all(np.array_equal(video.image(k), shown[k]) for k in (5, 17, 3))
