"""The projection tracker: known gripper positions projected through the camera (exact in simulation)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from rac_core.backend import ARMS
from rac_core.errors import InvalidInput
from rac_core.tracking.pinhole import PinholeCamera
from rac_core.tracking.types import (
    GripperPrompt,
    GripperTracker,
    GripperTracks,
    InvalidFrames,
    InvalidPrompt,
    Progress,
    check_frames,
    check_stride,
)


def gripper_world_from_sites(sites: np.ndarray, names: Sequence[str] = ARMS) -> dict[str, np.ndarray]:
    """``{name: (N, 3)}`` from per-frame gripper sites ``(N, G, 3)`` (``SimBackend.gripper_sites()`` stacked)."""
    a = np.asarray(sites, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (len(names), 3):
        raise InvalidInput(f"gripper sites must be (N, {len(names)}, 3), got {a.shape}")
    return {name: a[:, g].copy() for g, name in enumerate(names)}


def prompt_from_projection(
    camera: PinholeCamera, point_world: np.ndarray, *, box_radius_m: float | None = None
) -> GripperPrompt:
    """A SAM2 prompt for a gripper whose world position is known (for example from the backend).

    Always a point at the projected position; with ``box_radius_m`` also the box that bounds the
    projection of an axis-aligned cube of that half-size (metres) around the point, clipped to the
    image. Raises :class:`InvalidPrompt` when the point does not project onto the image.
    """
    p = np.asarray(point_world, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise InvalidPrompt(f"gripper position must be three finite world coordinates, got {point_world!r}")
    uv = camera.project(p)
    if not bool(camera.in_image(uv)):
        raise InvalidPrompt(f"gripper at {p.tolist()} does not project onto the {camera.width}x{camera.height} image")
    box = None
    if box_radius_m is not None:
        if not box_radius_m > 0:
            raise InvalidPrompt(f"box_radius_m must be positive, got {box_radius_m!r}")
        corners = p + box_radius_m * np.array(
            [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64
        )
        cuv = camera.project(corners)
        if np.any(np.isnan(cuv)):
            raise InvalidPrompt("the box around the gripper reaches behind the camera; use a smaller box_radius_m")
        lo = np.clip(cuv.min(axis=0), -0.5, [camera.width - 0.5, camera.height - 0.5])
        hi = np.clip(cuv.max(axis=0), -0.5, [camera.width - 0.5, camera.height - 0.5])
        box = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    return GripperPrompt(point=(float(uv[0]), float(uv[1])), box=box)


def prompts_from_projection(
    camera: PinholeCamera, gripper_world: Mapping[str, np.ndarray], *, frame: int = 0, box_radius_m: float | None = None
) -> dict[str, GripperPrompt]:
    """Prompts for every gripper on ``frame`` from per-frame world positions ``{name: (N, 3)}``."""
    return {
        name: prompt_from_projection(camera, np.asarray(traj)[frame], box_radius_m=box_radius_m)
        for name, traj in gripper_world.items()
    }


class ProjectionTracker(GripperTracker):
    """Exact tracks by projecting known gripper site positions through the camera (simulation).

    ``gripper_world`` holds, per gripper, its site's world position on every frame of the
    episode ``{name: (N, 3)}`` metres. A gripper is valid on a frame when its site is in front
    of the camera and projects onto the image. Occlusion is not modelled: a gripper hidden behind
    an object still counts as seen where it is.
    """

    name = "sim"

    def __init__(self, camera: PinholeCamera, gripper_world: Mapping[str, np.ndarray], *, stride: int = 1) -> None:
        self.camera = camera
        self.stride = check_stride(stride)
        if not gripper_world:
            raise InvalidInput("need the world positions of at least one gripper")
        lengths = set()
        arrays = {}
        for name, traj in gripper_world.items():
            a = np.asarray(traj, dtype=np.float64)
            if a.ndim != 2 or a.shape[1] != 3 or not np.all(np.isfinite(a)):
                raise InvalidInput(f"gripper {name!r} positions must be finite (N, 3), got {a.shape}", gripper=name)
            lengths.add(len(a))
            arrays[name] = a
        if len(lengths) != 1:
            raise InvalidInput(f"every gripper needs the same number of frames, got {sorted(lengths)}")
        self.gripper_world = arrays
        self.num_frames = lengths.pop()

    def track(
        self,
        frames: Sequence[np.ndarray] | None,
        prompts: Mapping[str, GripperPrompt] | None = None,
        *,
        progress: Progress | None = None,
    ) -> GripperTracks:
        """Project every processed frame's gripper sites.

        ``frames`` (optional) only checks that the episode has as many frames as positions and
        the camera's image size; ``prompts`` (optional) picks which grippers to report,
        otherwise all of them.
        """
        if frames is not None and len(frames) > 0:
            h, w = check_frames(frames)
            if len(frames) != self.num_frames:
                raise InvalidFrames(f"{len(frames)} frames but {self.num_frames} gripper positions per gripper")
            if (h, w) != (self.camera.height, self.camera.width):
                raise InvalidFrames(f"frames are {w}x{h}, the camera renders {self.camera.width}x{self.camera.height}")
        names = tuple(prompts) if prompts else tuple(self.gripper_world)
        missing = [n for n in names if n not in self.gripper_world]
        if missing:
            raise InvalidPrompt(f"no world positions for grippers {missing}", grippers=missing)
        idx = self.processed_indices(self.num_frames)
        pts = np.stack([self.gripper_world[n][idx] for n in names], axis=1)  # (T, G, 3)
        uv = self.camera.project(pts)
        valid = self.camera.in_image(uv)
        uv[~valid] = np.nan
        if progress is not None:
            progress(len(idx), len(idx))
        return GripperTracks(
            grippers=names,
            frame_indices=idx,
            positions=uv,
            valid=valid,
            image_size=(self.camera.height, self.camera.width),
        )
