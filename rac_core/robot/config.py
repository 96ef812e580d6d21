"""The robot config: one TOML file (``RAC_ROBOT_CONFIG``) describing a lab's arms and cameras.

Validated with pydantic; an invalid file raises ``RobotConfigError`` whose message names every
offending field by its dotted path (``arms.left.ip``, ``cameras.overhead.fps``). Units follow the
action convention (metres, radians), not the SDK's (millimetres, degrees): the backend converts.

Example (two arms side by side, as in the simulator)::

    [arms.left]
    ip = "192.168.1.208"
    base_position = [0.0, 0.40, 0.0]

    [arms.right]
    ip = "192.168.1.209"
    base_position = [0.0, -0.40, 0.0]

    [cameras.overhead]
    device = "/dev/video0"
    width = 640
    height = 480
    fps = 30
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from rac_core.backend import ARMS, CAMERA_NAMES, CameraIntrinsics
from rac_core.errors import InvalidInput

ENV_VAR = "RAC_ROBOT_CONFIG"  # environment variable naming the config file

Vec3 = tuple[float, float, float]
PositiveFloat = Annotated[float, Field(gt=0)]
HOME_JOINTS = (0.0, -0.35, 0.0, 0.95, 0.0, 1.30, 0.0)  # tool down in front of the base, as the simulator's home (rad)
# xArm 7 joint ranges from UFACTORY's user manual (deg), joints 1-7
JOINT_LIMITS_DEG = ((-360, 360), (-118, 120), (-360, 360), (-11, 225), (-360, 360), (-97, 180), (-360, 360))


class RobotConfigError(InvalidInput):
    """The robot config file is missing, not TOML, or has invalid fields (each named by its path)."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Gripper(_Strict):
    """The parallel gripper of one arm (UFACTORY xArm Gripper: positions in SDK pulses)."""

    model: Literal["xarm_gripper"] = "xarm_gripper"  # gripper kind; only UFACTORY's own for now
    open_position: float = 850.0  # SDK gripper position when fully open (pulses)
    closed_position: float = 0.0  # SDK gripper position when fully closed (pulses)
    max_opening: PositiveFloat = 0.085  # pad gap when fully open (m)
    speed: PositiveFloat = 5000.0  # gripper speed (SDK r/min)

    @model_validator(mode="after")
    def _distinct(self) -> Gripper:
        if self.open_position == self.closed_position:
            raise ValueError("open_position and closed_position must differ")
        return self


class Workspace(_Strict):
    """Box the tool centre point is clipped to, in the arm's action frame (m)."""

    low: Vec3 = (0.05, -0.75, 0.005)  # lower corner (m)
    high: Vec3 = (0.75, 0.75, 0.60)  # upper corner (m)

    @model_validator(mode="after")
    def _ordered(self) -> Workspace:
        if not all(lo < hi for lo, hi in zip(self.low, self.high, strict=True)):
            raise ValueError(f"low must be below high on every axis, got low={self.low} high={self.high}")
        return self


class Arm(_Strict):
    """One xArm 7: where it is, what it carries and how fast the controller may move it."""

    ip: Annotated[str, Field(min_length=1)]  # controller address (IPv4 or host name)
    base_position: Vec3 = (0.0, 0.0, 0.0)  # arm base origin in the world frame (m)
    base_rotvec: Vec3 = (0.0, 0.0, 0.0)  # arm base orientation in the world frame, rotation vector (rad)
    tcp_offset: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.172, 0.0, 0.0, 0.0)  # flange -> TCP: x y z (m), roll pitch yaw (rad)
    gripper: Gripper = Field(default_factory=Gripper)  # parallel gripper on the flange
    workspace: Workspace = Field(default_factory=Workspace)  # TCP box (m, action frame)
    reach: PositiveFloat = 0.70  # largest TCP distance from the shoulder axis (m); xArm 7 is 0.7
    max_tcp_speed: PositiveFloat = 0.25  # controller TCP speed limit (m/s)
    max_tcp_acc: PositiveFloat = 2.0  # controller TCP acceleration limit (m/s^2)
    collision_sensitivity: Annotated[int, Field(ge=0, le=5)] = 3  # controller collision detection, 0 off .. 5 most sensitive
    reduced_mode: bool = True  # let the controller enforce max_tcp_speed itself (reduced mode)
    home_joints: tuple[float, float, float, float, float, float, float] = HOME_JOINTS  # `rac robot home` pose, joints 1-7 (rad)
    max_joint_speed: PositiveFloat = 0.5  # joint speed of `rac robot home` (rad/s)
    max_joint_acc: PositiveFloat = 2.0  # joint acceleration of `rac robot home` (rad/s^2)


    @field_validator("home_joints")
    @classmethod
    def _home_in_range(cls, q: tuple[float, ...]) -> tuple[float, ...]:
        for i, (v, (lo, hi)) in enumerate(zip(q, JOINT_LIMITS_DEG, strict=True)):
            if not np.radians(lo) <= v <= np.radians(hi):
                raise ValueError(f"joint {i + 1} at {np.degrees(v):.1f} deg is outside the xArm 7's range [{lo}, {hi}] deg")
        return q


class Intrinsics(_Strict):
    """Pinhole intrinsics (pixels), OpenCV convention."""

    fx: PositiveFloat  # focal length x (pixels)
    fy: PositiveFloat  # focal length y (pixels)
    cx: float  # principal point x (pixels)
    cy: float  # principal point y (pixels)


class Camera(_Strict):
    """One camera: a UVC device (``device``) or a RealSense (``serial``), its mode and calibration."""

    kind: Literal["uvc", "realsense"] = "uvc"  # driver: OpenCV V4L2, or pyrealsense2
    device: str | int | None = None  # UVC device path or index (uvc)
    serial: str | None = None  # RealSense serial number (realsense)
    width: Annotated[int, Field(gt=0)] = 640  # image width (pixels)
    height: Annotated[int, Field(gt=0)] = 480  # image height (pixels)
    fps: Annotated[int, Field(gt=0, le=240)] = 30  # frame rate (Hz)
    exposure: float | None = None  # fixed exposure (driver units); None = auto
    intrinsics: Intrinsics | None = None  # calibration; None = unknown (projection tracker off)
    extrinsics: tuple[tuple[float, float, float, float], ...] | None = None  # 4x4 camera-to-world (m); None = unknown
    mount: Literal["world", "left", "right"] = "world"  # what the extrinsics are relative to: world or an arm's flange

    @model_validator(mode="after")
    def _source(self) -> Camera:
        if self.kind == "uvc" and self.device is None:
            raise ValueError("a uvc camera needs device (path such as /dev/video0, or an index)")
        if self.kind == "realsense" and not self.serial:
            raise ValueError("a realsense camera needs serial")
        if self.extrinsics is not None:
            m = np.asarray(self.extrinsics, dtype=float)
            if m.shape != (4, 4):
                raise ValueError(f"extrinsics must be a 4x4 matrix, got shape {m.shape}")
            r = m[:3, :3]
            if not (np.allclose(r.T @ r, np.eye(3), atol=1e-3) and np.allclose(m[3], [0, 0, 0, 1])):
                raise ValueError("extrinsics must be a rigid transform (orthonormal rotation, last row 0 0 0 1)")
        return self

    def camera_intrinsics(self) -> CameraIntrinsics | None:
        """The intrinsics as the ``Backend`` reports them, or None when not calibrated."""
        if self.intrinsics is None:
            return None
        i = self.intrinsics
        return CameraIntrinsics(width=self.width, height=self.height, fx=i.fx, fy=i.fy, cx=i.cx, cy=i.cy)


class Arms(_Strict):
    """The two arms, in ``ARMS`` order."""

    left: Arm  # the arm whose action block comes first
    right: Arm  # the second block


class RobotConfig(_Strict):
    """A whole station: two arms, its cameras and the control rate."""

    arms: Arms  # the two xArm 7s
    cameras: dict[str, Camera] = Field(default_factory=dict)  # camera name -> camera; names from CAMERA_NAMES
    control_hz: Annotated[float, Field(gt=0, le=250)] = 60.0  # servo command rate (Hz); the controller takes up to 250
    stand_in: bool = False  # drive the MuJoCo stand-in for the SDK instead of real controllers
    max_command_latency: Annotated[float, Field(gt=0, le=1.0)] = 0.05  # a servo command slower than this holds both arms (s)

    @field_validator("cameras")
    @classmethod
    def _camera_names(cls, cameras: dict[str, Camera]) -> dict[str, Camera]:
        unknown = sorted(set(cameras) - set(CAMERA_NAMES))
        if unknown:
            raise ValueError(f"unknown camera names {unknown}; expected a subset of {list(CAMERA_NAMES)}")
        return cameras

    def arm(self, name: str) -> Arm:
        """The arm called ``name`` (one of ``ARMS``)."""
        return getattr(self.arms, name)

    @property
    def arm_names(self) -> tuple[str, ...]:
        """Arm names in action order."""
        return ARMS


def _field_path(loc: tuple) -> str:
    return ".".join(str(p) for p in loc) or "(file)"


def parse_robot_config(data: dict, source: str = "robot config") -> RobotConfig:
    """Validate a decoded config; ``RobotConfigError`` names every invalid field."""
    try:
        return RobotConfig.model_validate(data)
    except ValidationError as exc:
        problems = [f"{_field_path(e['loc'])}: {e['msg']}" for e in exc.errors()]
        fields = [_field_path(e["loc"]) for e in exc.errors()]
        raise RobotConfigError(f"{source} is invalid: " + "; ".join(problems), fields=fields) from None


def load_robot_config(path: str | os.PathLike | None = None) -> RobotConfig:
    """Read the TOML file at ``path`` (default: ``$RAC_ROBOT_CONFIG``) and validate it."""
    if path is None:
        path = os.environ.get(ENV_VAR)
        if not path:
            raise RobotConfigError(f"no robot config: pass a file or set {ENV_VAR}", fields=[ENV_VAR])
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise RobotConfigError(f"robot config {p} does not exist", fields=["(file)"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise RobotConfigError(f"robot config {p} is not valid TOML: {exc}", fields=["(file)"]) from None
    return parse_robot_config(data, source=f"robot config {p}")
