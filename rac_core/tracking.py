"""Gripper tracking on the overhead camera: where each gripper is, in pixels, frame by frame.

Two trackers share one interface, :class:`GripperTracker`:

- :class:`Sam2Tracker` follows each gripper through the episode's overhead frames with SAM2's
  video predictor, prompted by a point or a box per gripper on the first frame. It is what a real
  camera needs. Weights come from a local checkpoint file; nothing is ever downloaded.
- :class:`ProjectionTracker` projects the gripper sites' known 3D world positions through the
  camera's pinhole model. In simulation that is exact, so it is also the reference SAM2 is
  measured against.

Pixel convention (OpenCV): ``u`` grows to the right, ``v`` downwards, and integer coordinates are
pixel *centres*, so pixel ``(row, col)`` is the point ``(u=col, v=row)`` and the image spans
``[-0.5, W-0.5] x [-0.5, H-0.5]``. The camera frame is OpenCV's too: x right, y down, z forward
(looking direction). MuJoCo cameras look down their -z axis with y up; :func:`camera_from_mujoco`
converts.
"""

from __future__ import annotations

import logging
import tempfile
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rac_core.backend import ARMS
from rac_core.errors import InvalidInput, NotFound, RacError

log = logging.getLogger(__name__)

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


# ---------------------------------------------------------------------------------------------
# Data passed in and out of trackers
# ---------------------------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------------------------
# Pinhole maths
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole camera: intrinsics in pixels and its pose as a world-to-camera transform.

    The camera frame is OpenCV's (x right, y down, z forward); pixel centres are integers.
    """

    fx: float  # focal length along u (pixels)
    fy: float  # focal length along v (pixels)
    cx: float  # principal point u (pixels)
    cy: float  # principal point v (pixels)
    width: int  # image width (pixels)
    height: int  # image height (pixels)
    T_cam_world: np.ndarray  # (4, 4) rigid transform taking world points to camera-frame points (metres)

    def __post_init__(self) -> None:
        values = np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float64)
        if not np.all(np.isfinite(values)) or self.fx <= 0 or self.fy <= 0:
            raise InvalidCamera(f"need finite intrinsics with fx, fy > 0, got {values.tolist()}")
        if self.width < 1 or self.height < 1:
            raise InvalidCamera(f"image size must be positive, got {self.width}x{self.height}")
        T = np.asarray(self.T_cam_world, dtype=np.float64)
        check_rigid(T)
        object.__setattr__(self, "T_cam_world", T)

    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsic matrix."""
        return intrinsic_matrix(self.fx, self.fy, self.cx, self.cy)

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Pixels ``(..., 2)`` of world points ``(..., 3)``; NaN for points at or behind the camera."""
        return project_points(self.K, self.T_cam_world, points_world)

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """Whether pixels ``(..., 2)`` fall on the image (NaN counts as outside)."""
        uv = np.asarray(uv, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            return (
                (uv[..., 0] >= -0.5)
                & (uv[..., 0] <= self.width - 0.5)
                & (uv[..., 1] >= -0.5)
                & (uv[..., 1] <= self.height - 0.5)
            )


def intrinsic_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def check_rigid(T: np.ndarray, tol: float = 1e-6) -> None:
    """Refuse anything but a finite 4x4 rigid transform ``[[R, t], [0, 1]]`` with R a rotation."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InvalidCamera(f"T_cam_world must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if (
        not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol)
        or not np.allclose(R.T @ R, np.eye(3), atol=tol)
        or np.linalg.det(R) < 0
    ):
        raise InvalidCamera("T_cam_world must be a rigid transform (rotation + translation)")


def project_points(K: np.ndarray, T_cam_world: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Project world points through a pinhole camera.

    ``p_cam = R @ p_world + t`` with ``[R | t] = T_cam_world[:3]``, then
    ``u = fx * x / z + cx`` and ``v = fy * y / z + cy`` (with a skew term if ``K[0, 1]`` is
    set). ``points`` is ``(..., 3)``; the result is ``(..., 2)`` and NaN where ``z <= 0``
    (the point is at or behind the camera and has no image).
    """
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_cam_world, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise InvalidCamera(f"need K (3, 3) and T_cam_world (4, 4), got {K.shape} and {T.shape}")
    if pts.shape[-1:] != (3,):
        raise InvalidInput(f"points must have shape (..., 3), got {pts.shape}")
    cam = pts @ T[:3, :3].T + T[:3, 3]
    z = cam[..., 2]
    ahead = z > 0
    safe_z = np.where(ahead, z, 1.0)
    pix = cam @ K.T
    uv = pix[..., :2] / safe_z[..., None]
    uv[~ahead] = np.nan
    return uv


def camera_from_mujoco(model: Any, data: Any, camera: str | int, width: int, height: int) -> PinholeCamera:
    """The pinhole model of a MuJoCo perspective camera as rendered at ``width`` x ``height``.

    Uses ``data.cam_xpos`` / ``data.cam_xmat`` (call ``mj_forward`` / ``mj_kinematics`` first).
    MuJoCo's camera looks down its -z axis with y up; OpenCV's looks down +z with y down, so the
    camera axes are flipped: ``R_world_cv = R_world_mj @ diag(1, -1, -1)``. MuJoCo's vertical
    field of view ``fovy`` spans the full image height, so ``fy = (H / 2) / tan(fovy / 2)`` and
    square pixels give ``fx = fy``; the optical axis hits the image centre, which in pixel-centre
    coordinates is ``((W - 1) / 2, (H - 1) / 2)``.
    """
    import mujoco  # local import: the projection maths above must not need MuJoCo

    cam_id = camera if isinstance(camera, int) else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam_id < 0 or cam_id >= model.ncam:
        raise InvalidInput(f"no camera {camera!r} in the MuJoCo model", camera=camera)
    if int(model.cam_projection[cam_id]) != 0:
        raise UnsupportedCamera(f"camera {camera!r} is orthographic; only perspective cameras are modelled")
    if np.any(np.asarray(model.cam_sensorsize[cam_id]) > 0):
        raise UnsupportedCamera(f"camera {camera!r} uses sensor-size intrinsics; only fovy cameras are modelled")
    fovy = np.deg2rad(float(model.cam_fovy[cam_id]))
    f = (height / 2.0) / np.tan(fovy / 2.0)
    R_world_mj = np.asarray(data.cam_xmat[cam_id], dtype=np.float64).reshape(3, 3)
    if not np.any(R_world_mj):
        raise InvalidInput("the camera pose is not computed yet: call mujoco.mj_forward(model, data) first")
    R_world_cv = R_world_mj @ np.diag([1.0, -1.0, -1.0])
    p_world = np.asarray(data.cam_xpos[cam_id], dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = R_world_cv.T
    T[:3, 3] = -R_world_cv.T @ p_world
    return PinholeCamera(
        fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=int(width), height=int(height), T_cam_world=T
    )


def camera_from_backend(backend: Any, camera: str = "overhead") -> PinholeCamera:
    """The pinhole model of a backend's camera at its current state (e.g. ``rac_core.sim.SimBackend``).

    Needs ``camera_intrinsics(name)`` (a ``CameraIntrinsics``, pixel centres at integers) and
    ``camera_extrinsics(name)`` (4x4 world-to-camera, OpenCV axes), which the simulator provides.
    """
    extrinsics = getattr(backend, "camera_extrinsics", None)
    if extrinsics is None:
        raise UnsupportedCamera(f"{type(backend).__name__} does not report camera extrinsics; use the sam2 tracker")
    k = backend.camera_intrinsics(camera)
    return PinholeCamera(
        fx=float(k.fx),
        fy=float(k.fy),
        cx=float(k.cx),
        cy=float(k.cy),
        width=int(k.width),
        height=int(k.height),
        T_cam_world=np.asarray(extrinsics(camera), dtype=np.float64),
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


# ---------------------------------------------------------------------------------------------
# SAM2
# ---------------------------------------------------------------------------------------------


def mask_centroid(
    mask: np.ndarray, *, min_area_px: int = 1, max_area_fraction: float = 1.0
) -> tuple[tuple[float, float], bool]:
    """Centroid ``(u, v)`` of a boolean HxW mask and whether it counts as a detection.

    A detection needs at least ``min_area_px`` pixels and at most ``max_area_fraction`` of the
    image; otherwise the centroid is ``(nan, nan)`` and the flag False.
    """
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise InvalidInput(f"mask must be 2-D, got shape {m.shape}")
    area = int(m.sum())
    if area < max(1, min_area_px) or area > max_area_fraction * m.size:
        return (float("nan"), float("nan")), False
    vs, us = np.nonzero(m)
    return (float(us.mean()), float(vs.mean())), True


class Sam2Tracker(GripperTracker):
    """SAM2 video tracking of each gripper, one SAM2 object per gripper.

    The frames (every ``stride``-th) are written as JPEGs to a temporary folder, which is what
    the installed predictor reads; each gripper is prompted on the first frame with
    ``add_new_points_or_box``; ``propagate_in_video`` yields per-frame mask logits, and a
    gripper's position is the centroid of its mask (logits > 0).

    ``checkpoint`` is a local file; ``None`` builds randomly initialised weights, which is only
    useful for tests of the code path (the tracks mean nothing). ``image_size`` overrides the
    model's input resolution (the configs use 1024); a smaller one runs faster and is less
    accurate. The SAM2 state holds every processed frame in memory at that resolution
    (about 12 MB per frame at 1024), so long episodes want a stride.
    """

    name = "sam2"

    def __init__(
        self,
        *,
        config: str = "configs/sam2.1/sam2.1_hiera_t.yaml",
        checkpoint: Path | str | None,
        stride: int = 1,
        device: str | None = None,
        image_size: int | None = None,
        min_area_px: int = 4,
        max_area_fraction: float = 0.25,
        jpeg_quality: int = 95,
    ) -> None:
        self.config = config  # SAM2 model config name inside the sam2 package
        self.checkpoint = None if checkpoint is None else Path(checkpoint)  # local .pt file, None = random init
        if self.checkpoint is not None and not self.checkpoint.is_file():
            raise CheckpointNotFound(
                f"SAM2 checkpoint {str(self.checkpoint)!r} does not exist; set RAC_SAM2_CHECKPOINT to a local file "
                "(nothing is downloaded)",
                path=str(self.checkpoint),
            )
        self.stride = check_stride(stride)  # track every stride-th frame (frames)
        self.device = device or _default_device()  # torch device the model runs on
        if image_size is not None and (image_size < 64 or image_size % 16):
            raise InvalidInput(f"SAM2 image_size must be a multiple of 16 and >= 64, got {image_size}")
        self.image_size = image_size  # model input resolution (pixels, square); None = the config's
        self.min_area_px = min_area_px  # smallest mask that counts as a detection (pixels)
        self.max_area_fraction = max_area_fraction  # largest plausible gripper mask (fraction of image)
        self.jpeg_quality = jpeg_quality  # quality of the temporary JPEG frames (0-100)
        self._predictor: Any = None

    @property
    def predictor(self) -> Any:
        """The SAM2 video predictor, built on first use and kept for later episodes."""
        if self._predictor is None:
            self._predictor = self._build()
        return self._predictor

    def _build(self) -> Any:
        from hydra.errors import MissingConfigException
        from sam2.build_sam import build_sam2_video_predictor

        overrides = [] if self.image_size is None else [f"++model.image_size={self.image_size}"]
        try:
            predictor = build_sam2_video_predictor(
                self.config,
                ckpt_path=None if self.checkpoint is None else str(self.checkpoint),
                device=self.device,
                hydra_overrides_extra=overrides,
            )
        except MissingConfigException as exc:
            raise UnknownSam2Config(f"sam2 ships no model config {self.config!r}", config=self.config) from exc
        except Exception as exc:  # whatever a foreign file makes torch.load / load_state_dict raise
            if self.checkpoint is None:
                raise
            detail = f"{type(exc).__name__}: {exc}"
            raise InvalidCheckpoint(
                f"{str(self.checkpoint)!r} is not a SAM2 checkpoint for config {self.config!r} ({detail[:300]})",
                path=str(self.checkpoint),
            ) from exc
        log.info(
            "SAM2 video predictor %s on %s (image size %d, %s)",
            self.config,
            self.device,
            predictor.image_size,
            "random weights" if self.checkpoint is None else self.checkpoint.name,
        )
        return predictor

    def track(
        self,
        frames: Sequence[np.ndarray],
        prompts: Mapping[str, GripperPrompt],
        *,
        progress: Progress | None = None,
    ) -> GripperTracks:
        """Track each prompted gripper through every ``stride``-th frame with SAM2."""
        import torch

        height, width = check_frames(frames)
        if not prompts:
            raise InvalidPrompt("SAM2 needs a prompt (point or box) for at least one gripper on frame 0")
        for name, prompt in prompts.items():
            if not isinstance(prompt, GripperPrompt):
                raise InvalidPrompt(f"prompt for gripper {name!r} must be a GripperPrompt", gripper=name)
            prompt.check_inside(width, height, name)
        names = tuple(prompts)
        idx = self.processed_indices(len(frames))
        positions = np.full((len(idx), len(names), 2), np.nan)
        valid = np.zeros((len(idx), len(names)), dtype=bool)
        predictor = self.predictor
        autocast = (
            torch.autocast("cuda", dtype=torch.bfloat16)
            if str(self.device).startswith("cuda")
            else torch.autocast("cpu", enabled=False)
        )
        with tempfile.TemporaryDirectory(prefix="rac-sam2-") as folder, torch.inference_mode(), autocast:
            self._write_jpegs(frames, idx, Path(folder))
            with warnings.catch_warnings():
                # sam2's optional CUDA extension (hole filling) is not built in wheels; it says so per frame
                warnings.filterwarnings("ignore", message=r".*cannot import name '_C'.*")
                state = predictor.init_state(video_path=folder, offload_video_to_cpu=True)
                try:
                    for obj_id, name in enumerate(names):
                        p = prompts[name]
                        kwargs: dict[str, Any] = {}
                        if p.point is not None:
                            kwargs["points"] = np.array([p.point], dtype=np.float32)
                            kwargs["labels"] = np.array([1], dtype=np.int32)
                        if p.box is not None:
                            kwargs["box"] = np.array(p.box, dtype=np.float32)
                        predictor.add_new_points_or_box(state, frame_idx=0, obj_id=obj_id, **kwargs)
                    done = 0
                    for local_idx, obj_ids, mask_logits in predictor.propagate_in_video(state):
                        masks = (mask_logits[:, 0] > 0).cpu().numpy()
                        for k, obj_id in enumerate(obj_ids):
                            uv, ok = mask_centroid(
                                masks[k], min_area_px=self.min_area_px, max_area_fraction=self.max_area_fraction
                            )
                            positions[local_idx, obj_id] = uv
                            valid[local_idx, obj_id] = ok
                        done += 1
                        if progress is not None:
                            progress(done, len(idx))
                except (RuntimeError, ValueError) as exc:
                    raise TrackerFailed(f"SAM2 failed while tracking: {exc}") from exc
                finally:
                    predictor.reset_state(state)
        return GripperTracks(
            grippers=names, frame_indices=idx, positions=positions, valid=valid, image_size=(height, width)
        )

    def _write_jpegs(self, frames: Sequence[np.ndarray], idx: np.ndarray, folder: Path) -> None:
        # the predictor reads "<n>.jpg" in numeric order, n = position in the processed sequence
        params = [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)]
        for n, i in enumerate(idx):
            bgr = cv2.cvtColor(np.ascontiguousarray(frames[int(i)]), cv2.COLOR_RGB2BGR)
            if not cv2.imwrite(str(folder / f"{n:06d}.jpg"), bgr, params):
                raise TrackerFailed(f"could not write a temporary JPEG frame to {folder}")


def _default_device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"
