"""UVCCamera through real OpenCV capture (a recorded file stands in for the device node)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from rac_core.robot.camera import CameraError, UVCCamera, open_camera
from rac_core.robot.config import Camera as CameraConfig


@pytest.fixture
def video(tmp_path):
    """A 2-second MJPG clip whose frames get brighter, so a newer frame is recognisable."""
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    for i in range(60):
        writer.write(np.full((48, 64, 3), 4 * i, dtype=np.uint8))
    writer.release()
    return str(path)


def test_frames_arrive_in_their_own_thread_with_capture_times(video):
    cam = UVCCamera("overhead", CameraConfig(device=video, width=64, height=48, fps=30))
    cam.start()
    try:
        before = time.monotonic()
        first = cam.wait_for_frame(timeout=5.0)
        later = cam.wait_for_frame(after_seq=first.seq + 5, timeout=5.0)
        assert first.image.shape == (48, 64, 3) and first.image.dtype == np.uint8
        assert later.t_capture > first.t_capture and later.t_capture >= before - 1.0
        assert later.image.mean() > first.image.mean()  # the newer frame is the brighter one
        t0 = time.perf_counter()
        for _ in range(1000):
            cam.latest()
        assert time.perf_counter() - t0 < 0.1  # reading never waits on the camera
        assert 10 < cam.measured_fps() < 60
    finally:
        cam.stop()


def test_a_missing_device_is_a_camera_error(tmp_path):
    cam = UVCCamera("overhead", CameraConfig(device=str(tmp_path / "none.avi")))
    with pytest.raises(CameraError, match="cannot open"):
        cam.start()


def test_a_realsense_camera_without_pyrealsense2_says_what_to_install():
    try:
        import pyrealsense2  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("pyrealsense2 is installed: this checks the message without it")
    camera = open_camera("left_wrist", CameraConfig(kind="realsense", serial="123"))
    with pytest.raises(CameraError, match="pip install pyrealsense2"):
        camera.start()
