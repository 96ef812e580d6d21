"""What trackers take and give: prompts, tracks, the errors, and the :class:`GripperTracker` interface
(pixel convention: see ``rac_core.tracking``)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from rac_core.errors import InvalidInput, NotFound, RacError

Progress = Callable[[int, int], None]  # (frames done, frames to do)


class InvalidFrames(InvalidInput):
    """Frames are not a non-empty sequence of same-sized uint8 HxWx3 RGB images."""


class InvalidPrompt(InvalidInput):
    """A gripper prompt is missing, malformed, or outside the first frame."""


class InvalidCamera(InvalidInput):
    """Camera parameters are malformed (non-finite, non-positive focal length, not a rigid transform)."""


class UnsupportedCamera(InvalidInput):
    """A MuJoCo camera whose projection this module does not model (orthographic, sensor-size intrinsics)."""


class CheckpointNotFound(NotFound):
    """The configured SAM2 checkpoint path does not exist (nothing is downloaded in its place)."""


class InvalidCheckpoint(InvalidInput):
    """The configured SAM2 checkpoint file exists but does not load into the configured model."""


class UnknownSam2Config(InvalidInput):
    """The configured SAM2 model config name is not one the installed ``sam2`` package ships."""


class TrackerFailed(RacError):
    """The tracking model raised while processing an episode."""


@dataclass(frozen=True)
class GripperPrompt:
    """Where one gripper is on the first frame: a positive point, a box, or both (pixels)."""

    point: tuple[float, float] | None = None  # (u, v) pixel on the gripper
    box: tuple[float, float, float, float] | None = None  # (u0, v0, u1, v1) pixels around the gripper

    def __post_init__(self) -> None:
        if self.point is None and self.box is None:
            raise InvalidPrompt("a gripper prompt needs a point or a box")
        if self.point is not None:
            p = np.asarray(self.point, dtype=np.float64)
            if p.shape != (2,) or not np.all(np.isfinite(p)):
                raise InvalidPrompt(f"point must be two finite pixel coordinates (u, v), got {self.point!r}")
        if self.box is not None:
            b = np.asarray(self.box, dtype=np.float64)
            if b.shape != (4,) or not np.all(np.isfinite(b)) or b[2] <= b[0] or b[3] <= b[1]:
                raise InvalidPrompt(f"box must be finite (u0, v0, u1, v1) with u1 > u0 and v1 > v0, got {self.box!r}")

    def check_inside(self, width: int, height: int, gripper: str) -> None:
        """Refuse a prompt whose point or box centre lies outside a ``width`` x ``height`` image."""
        centres = []
        if self.point is not None:
            centres.append(self.point)
        if self.box is not None:
            centres.append(((self.box[0] + self.box[2]) / 2, (self.box[1] + self.box[3]) / 2))
        for u, v in centres:
            if not (-0.5 <= u <= width - 0.5 and -0.5 <= v <= height - 0.5):
                raise InvalidPrompt(
                    f"prompt for gripper {gripper!r} at ({u:.1f}, {v:.1f}) is outside the {width}x{height} frame",
                    gripper=gripper,
                )


@dataclass(frozen=True)
class GripperTracks:
    """Per processed frame, per gripper: pixel position of the gripper and whether it was found.

    ``positions[i, g]`` is the ``(u, v)`` pixel of gripper ``grippers[g]`` on episode frame
    ``frame_indices[i]``; it is NaN where ``valid[i, g]`` is False.
    """

    grippers: tuple[str, ...]  # gripper names, the order of the second axis
    frame_indices: np.ndarray  # (T,) int64 episode frame index of each processed frame
    positions: np.ndarray  # (T, G, 2) float64 (u, v) pixels; NaN where not valid
    valid: np.ndarray  # (T, G) bool, gripper found on that frame
    image_size: tuple[int, int]  # (height, width) of the frames, pixels

    def __post_init__(self) -> None:
        t, g = len(self.frame_indices), len(self.grippers)
        if self.positions.shape != (t, g, 2) or self.valid.shape != (t, g):
            raise InvalidInput(
                f"tracks need positions (T, G, 2) and valid (T, G) for T={t}, G={g}; "
                f"got {self.positions.shape} and {self.valid.shape}"
            )

    def __len__(self) -> int:
        return len(self.frame_indices)

    def of(self, gripper: str) -> tuple[np.ndarray, np.ndarray]:
        """``(positions (T, 2), valid (T,))`` of one gripper."""
        try:
            g = self.grippers.index(gripper)
        except ValueError:
            raise InvalidInput(f"no gripper {gripper!r} in tracks of {self.grippers}", gripper=gripper) from None
        return self.positions[:, g], self.valid[:, g]


def check_frames(frames: Sequence[np.ndarray]) -> tuple[int, int]:
    """Check that ``frames`` are same-sized uint8 HxWx3 images; return ``(height, width)``."""
    if len(frames) == 0:
        raise InvalidFrames("need at least one frame")
    first = np.asarray(frames[0])
    if first.dtype != np.uint8 or first.ndim != 3 or first.shape[2] != 3:
        raise InvalidFrames(f"frames must be uint8 HxWx3 RGB, got {first.dtype} {first.shape}")
    for i, f in enumerate(frames):
        if f.shape != first.shape or f.dtype != np.uint8:
            raise InvalidFrames(f"frame {i} is {f.dtype} {f.shape}, frame 0 is uint8 {first.shape}", frame=i)
    return int(first.shape[0]), int(first.shape[1])


def check_stride(stride: int) -> int:
    """A frame stride is a positive integer: track frames 0, stride, 2*stride, ..."""
    if int(stride) != stride or stride < 1:
        raise InvalidInput(f"frame stride must be a positive integer, got {stride!r}", stride=stride)
    return int(stride)


class GripperTracker(ABC):
    """Finds each gripper's pixel position on the overhead frames of one episode.

    Implementations process every ``stride``-th frame (0, stride, 2*stride, ...) and return one
    position and validity flag per gripper per processed frame.
    """

    name: str  # what the tracker is called in artifacts and the CLI ("sam2", "sim")
    stride: int  # process every stride-th frame (frames)

    @abstractmethod
    def track(
        self,
        frames: Sequence[np.ndarray],
        prompts: Mapping[str, GripperPrompt],
        *,
        progress: Progress | None = None,
    ) -> GripperTracks:
        """Track the grippers named in ``prompts`` through ``frames`` (uint8 HxWx3 RGB).

        ``prompts`` locates each gripper on frame 0. ``progress(done, total)`` is called as
        processed frames complete. Raises :class:`InvalidFrames` / :class:`InvalidPrompt` for bad
        input.
        """

    def processed_indices(self, num_frames: int) -> np.ndarray:
        """Episode frame indices this tracker processes for an episode of ``num_frames`` frames."""
        return np.arange(0, num_frames, self.stride, dtype=np.int64)
