"""Cameras of the real station: a ``Camera`` interface and a USB/UVC camera through OpenCV.

Each camera captures in its own thread, so the control loop never waits on one: ``latest()``
returns the newest frame at once, stamped with the monotonic time it was taken off the driver
(``time.monotonic()`` right after ``grab()``, before decoding), so a recorder can line frames up
with robot state. The first frame may take a while (the device opens); ``wait_for_frame`` has a
deadline for callers that need one.
"""

from __future__ import annotations

import abc
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from rac_core.backend import CameraIntrinsics
from rac_core.errors import RacError
from rac_core.robot.config import Camera as CameraConfig


class CameraError(RacError):
    """A camera could not be opened, or stopped delivering frames."""


@dataclass(frozen=True)
class Frame:
    """One captured image."""

    image: np.ndarray  # uint8 HxWx3, RGB
    t_capture: float  # monotonic time the frame was taken off the driver (s)
    seq: int  # frames captured before this one since start()


class Camera(abc.ABC):
    """A camera that captures on its own; the control loop only ever reads its newest frame."""

    name: str

    @abc.abstractmethod
    def start(self) -> None:
        """Open the device and start capturing; ``CameraError`` when it cannot be opened."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop capturing and release the device; safe to call twice."""

    @abc.abstractmethod
    def latest(self) -> Frame | None:
        """The newest frame, without waiting; None before the first one."""

    @property
    @abc.abstractmethod
    def intrinsics(self) -> CameraIntrinsics | None:
        """The calibration from the config, or None when not calibrated."""

    @abc.abstractmethod
    def measured_fps(self) -> float:
        """Frames per second over the last second or so of capture (0 before two frames)."""

    def wait_for_frame(self, after_seq: int = -1, timeout: float = 5.0) -> Frame:
        """The first frame newer than ``after_seq``; ``CameraError`` after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            frame = self.latest()
            if frame is not None and frame.seq > after_seq:
                return frame
            time.sleep(0.002)
        raise CameraError(f"camera {self.name!r} delivered no frame within {timeout} s", camera=self.name)


class UVCCamera(Camera):
    """A USB (UVC) camera through ``cv2.VideoCapture`` (V4L2 on Linux) at the config's mode."""

    def __init__(self, name: str, config: CameraConfig) -> None:
        self.name = name
        self.config = config
        self._cap = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._times: deque[float] = deque(maxlen=64)
        self.error: str | None = None  # why capture stopped, when it did

    def start(self) -> None:
        """Open the device at the configured resolution, fps and exposure; start the capture thread."""
        import cv2

        if self._thread is not None:
            return
        device = self.config.device
        api = cv2.CAP_V4L2 if isinstance(device, int) or str(device).startswith("/dev/") else cv2.CAP_ANY
        cap = cv2.VideoCapture(device, api)
        if not cap.isOpened():
            raise CameraError(f"camera {self.name!r}: cannot open {device!r}", camera=self.name, device=device)
        c = self.config
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, c.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, c.height)
        cap.set(cv2.CAP_PROP_FPS, c.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # keep the driver's queue short: newest frames, not old ones
        if c.exposure is not None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2: 1 = manual
            cap.set(cv2.CAP_PROP_EXPOSURE, c.exposure)
        self._cap = cap
        self._stop.clear()
        self._thread = threading.Thread(target=self._capture, name=f"camera-{self.name}", daemon=True)
        self._thread.start()

    def _capture(self) -> None:
        import cv2

        seq = 0
        period = 1.0 / self.config.fps
        while not self._stop.is_set():
            if not self._cap.grab():
                self.error = "the device stopped delivering frames"
                return
            t = time.monotonic()
            ok, bgr = self._cap.retrieve()
            if not ok:
                self.error = "a frame could not be decoded"
                return
            frame = Frame(image=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), t_capture=t, seq=seq)
            with self._lock:
                self._latest = frame
                self._times.append(t)
            seq += 1
            if self._is_file:
                self._stop.wait(period)  # a recorded file plays at the configured rate, as a device would

    @property
    def _is_file(self) -> bool:
        return isinstance(self.config.device, str) and not self.config.device.startswith("/dev/")

    def stop(self) -> None:
        """Stop the capture thread and release the device."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def latest(self) -> Frame | None:
        """The newest frame, without waiting."""
        with self._lock:
            return self._latest

    @property
    def intrinsics(self) -> CameraIntrinsics | None:
        """The config's calibration at the configured resolution."""
        return self.config.camera_intrinsics()

    def measured_fps(self) -> float:
        """Capture rate over the recent frames (Hz)."""
        with self._lock:
            times = list(self._times)
        if len(times) < 2 or times[-1] <= times[0]:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])


def open_camera(name: str, config: CameraConfig) -> Camera:
    """The camera a config entry describes (UVC now; RealSense is not implemented yet)."""
    if config.kind == "uvc":
        return UVCCamera(name, config)
    raise CameraError(f"camera {name!r}: kind {config.kind!r} is not supported yet (only uvc)", camera=name)
