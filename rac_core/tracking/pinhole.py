"""Pinhole maths: intrinsics, rigid transforms, projection, and cameras read from MuJoCo or a backend."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from rac_core.errors import InvalidInput
from rac_core.tracking.types import InvalidCamera, UnsupportedCamera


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
