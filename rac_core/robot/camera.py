"""Cameras of the real station: a ``Camera`` interface, USB/UVC cameras through OpenCV and Intel
RealSense cameras through ``pyrealsense2`` (optional; imported only when one is configured).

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


class _Captured(Camera):
    """A camera read by a capture thread of its own; subclasses open, read and release the device."""

    def __init__(self, name: str, config: CameraConfig) -> None:
        self.name = name
        self.config = config
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._times: deque[float] = deque(maxlen=64)
        self.error: str | None = None  # why capture stopped, when it did

    @abc.abstractmethod
    def _open(self) -> None:
        """Open the device at the configured mode; ``CameraError`` when it cannot be opened."""

    @abc.abstractmethod
    def _read(self) -> tuple[np.ndarray, float] | None:
        """The next RGB image and its capture time, or None (with ``error`` set) when capture ends."""

    @abc.abstractmethod
    def _release(self) -> None:
        """Release the device."""

    def start(self) -> None:
        """Open the device and start the capture thread."""
        if self._thread is not None:
            return
        self._open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._capture, name=f"camera-{self.name}", daemon=True)
        self._thread.start()

    def _capture(self) -> None:
        seq = 0
        while not self._stop.is_set():
            got = self._read()
            if got is None:
                return
            frame = Frame(image=got[0], t_capture=got[1], seq=seq)
            with self._lock:
                self._latest = frame
                self._times.append(frame.t_capture)
            seq += 1

    def stop(self) -> None:
        """Stop the capture thread and release the device."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
            self._release()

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


class UVCCamera(_Captured):
    """A USB (UVC) camera through ``cv2.VideoCapture`` (V4L2 on Linux) at the config's mode.

    A ``device`` that is neither an index nor a ``/dev/`` path is a video file, played at the
    configured fps, over and over, as a device would deliver it (tests, benches, replaying a recording).
    """

    def _open(self) -> None:
        import cv2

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
        self._next = time.monotonic()

    def _read(self) -> tuple[np.ndarray, float] | None:
        import cv2

        if self._is_file:  # a recorded file plays at the configured rate, as a device would
            self._next += 1.0 / self.config.fps
            self._stop.wait(max(0.0, self._next - time.monotonic()))
        if not self._cap.grab() and not (self._is_file and self._rewind()):
            self.error = "the device stopped delivering frames"
            return None
        t = time.monotonic()
        ok, bgr = self._cap.retrieve()
        if not ok:
            self.error = "a frame could not be decoded"
            return None
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), t

    def _rewind(self) -> bool:
        import cv2

        self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        return self._cap.grab()

    @property
    def _is_file(self) -> bool:
        return isinstance(self.config.device, str) and not self.config.device.startswith("/dev/")

    def _release(self) -> None:
        self._cap.release()


class RealSenseCamera(_Captured):
    """An Intel RealSense colour stream through ``pyrealsense2`` (optional: ``pip install pyrealsense2``).

    Frames are stamped on arrival (``time.monotonic()`` when ``wait_for_frames`` returns them),
    the same clock as a UVC camera's; the device's own timestamp is not on that clock.
    """

    WAIT_MS = 1000  # longest wait for one frame before the camera counts as stopped (ms)

    def _open(self) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError:
            raise CameraError(f"camera {self.name!r}: a realsense camera needs pyrealsense2 "
                              "(pip install pyrealsense2)", camera=self.name) from None
        c = self.config
        rs_config = rs.config()
        rs_config.enable_device(str(c.serial))
        rs_config.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, c.fps)
        self._pipeline = rs.pipeline()
        try:
            profile = self._pipeline.start(rs_config)
        except RuntimeError as exc:
            raise CameraError(f"camera {self.name!r}: cannot open RealSense {c.serial}: {exc}",
                              camera=self.name, serial=c.serial) from None
        if c.exposure is not None:
            sensor = profile.get_device().first_color_sensor()
            sensor.set_option(rs.option.enable_auto_exposure, 0)
            sensor.set_option(rs.option.exposure, float(c.exposure))

    def _read(self) -> tuple[np.ndarray, float] | None:
        try:
            frames = self._pipeline.wait_for_frames(self.WAIT_MS)
        except RuntimeError:
            self.error = f"no frame within {self.WAIT_MS} ms"
            return None
        t = time.monotonic()
        color = frames.get_color_frame()
        if not color:
            self.error = "a frame set without a colour frame"
            return None
        return np.asanyarray(color.get_data()).copy(), t

    def _release(self) -> None:
        self._pipeline.stop()


def open_camera(name: str, config: CameraConfig) -> Camera:
    """The camera a config entry describes: UVC through OpenCV, or RealSense through pyrealsense2."""
    if config.kind == "uvc":
        return UVCCamera(name, config)
    return RealSenseCamera(name, config)
