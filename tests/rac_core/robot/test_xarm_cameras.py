"""XArmBackend's observations carry the cameras' frames: real OpenCV capture of recorded clips.

A generated MJPG clip stands in for each camera's device node (the hardware boundary): the frames
go through ``cv2.VideoCapture``'s decode path in the camera's own thread, into ``observe()``.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rac_core.backend import CAMERA_NAMES
from rac_core.robot.config import parse_robot_config
from rac_core.robot.xarm import xarm_backend
from tests.rac_core.robot.test_xarm_backend import CONFIG, wait_until

W, H = 64, 48


def write_clip(path, n: int = 300, fps: int = 30, shade: int = 0) -> str:
    """A 10 s MJPG clip whose frames get brighter (frame i has level ``shade + i // 2``)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    for i in range(n):
        writer.write(np.full((H, W, 3), shade + i // 2, dtype=np.uint8))
    writer.release()
    return str(path)


def camera_config(tmp_path) -> dict:
    """The stand-in config with the three cameras, each replaying a clip of its own."""
    cams = {name: {"device": write_clip(tmp_path / f"{name}.avi", shade=10 * k), "width": W, "height": H, "fps": 30,
                   "intrinsics": {"fx": 60.0, "fy": 60.0, "cx": W / 2, "cy": H / 2}}
            for k, name in enumerate(CAMERA_NAMES)}
    return {**CONFIG, "cameras": cams}


@pytest.fixture
def backend(tmp_path):
    backend = xarm_backend(parse_robot_config(camera_config(tmp_path)), noise=0.0)
    backend.connect()
    yield backend
    backend.close()


def test_observations_carry_every_cameras_newest_frame_stamped_at_capture(backend):
    assert backend.camera_names == CAMERA_NAMES
    assert backend.observation_spec.cameras == {name: (H, W, 3) for name in CAMERA_NAMES}
    assert backend.camera_intrinsics("overhead").fx == 60.0
    first = wait_until(lambda: (o := backend.observe()).images.keys() == set(CAMERA_NAMES) and o, timeout=10.0)
    assert first, "the cameras delivered no frames"
    for name in CAMERA_NAMES:
        image = first.images[name]
        assert image.shape == (H, W, 3) and image.dtype == np.uint8
        assert first.image_times[name] <= first.t_sim  # captured before the observation was taken
    later = wait_until(lambda: (o := backend.observe()).image_times["overhead"] > first.image_times["overhead"] + 0.2
                       and o, timeout=10.0)
    assert later, "the overhead camera stopped delivering frames"
    assert later.images["overhead"].mean() > first.images["overhead"].mean()  # a newer, brighter frame
    assert later.state.shape == first.state.shape and np.isfinite(later.state).all()


def test_close_stops_the_cameras(backend):
    cameras = list(backend.cameras.values())
    backend.close()
    assert backend.cameras == {} and all(c._thread is None for c in cameras)
