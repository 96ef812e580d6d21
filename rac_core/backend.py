"""The robot backend interface: what the station drives, whether the robot is simulated or real.

Shaped like lerobot's ``Robot``: a small abstract class with ``connect()`` / ``close()``,
``observe()`` and ``act(action) -> AppliedAction`` (the command actually sent, after clipping),
plus specs that describe shapes. The simulator (``rac_core.sim.SimBackend``) implements it now;
a real-robot backend implements the same class later.

Conventions shared by every backend:

* The action is 14-D, one block of 7 per arm in the order ``left, right``:
  ``[x, y, z, rx, ry, rz, gripper]`` = end-effector (tool centre point) target position in metres
  and orientation as a rotation vector in radians, both in that arm's robot base frame, and the
  gripper command in ``[0, 1]`` where ``0`` is fully open and ``1`` fully closed.
* ``Observation.state`` is float32 proprioception (see ``ObservationSpec.state_names``),
  ``Observation.privileged`` float32 object poses (simulation only; empty on a real robot),
  ``Observation.images`` uint8 HxWx3 frames by camera name, each with the sim/robot time it shows.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rac_core.errors import InvalidInput, RacError

ARMS = ("left", "right")  # order of the arms in actions and states
ACTION_DIM = 14  # 2 arms x (position 3 + rotation vector 3 + gripper 1)
ARM_ACTION_DIM = 7  # per-arm block of the action
CAMERA_NAMES = ("overhead", "left_wrist", "right_wrist")  # a station's cameras, in display order


class InvalidAction(InvalidInput):
    """An action that cannot be applied: wrong shape or dtype, or non-finite entries."""


class UnknownCamera(InvalidInput):
    """A camera name that the backend does not have."""

    def __init__(self, name: str, known: tuple[str, ...]) -> None:
        super().__init__(f"unknown camera {name!r}; expected one of {list(known)}", camera=name, expected=known)


class NotConnected(RacError):
    """The backend was used before ``connect()`` or after ``close()``."""


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of one camera (pixels); OpenCV convention, no distortion."""

    width: int  # image width (pixels)
    height: int  # image height (pixels)
    fx: float  # focal length along x (pixels)
    fy: float  # focal length along y (pixels)
    cx: float  # principal point x (pixels)
    cy: float  # principal point y (pixels)

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class ActionSpec:
    """Shape, bounds and meaning of the action vector."""

    shape: tuple[int, ...]  # (14,)
    low: np.ndarray  # per-entry lower bound (workspace box, rotation vector, gripper)
    high: np.ndarray  # per-entry upper bound
    names: tuple[str, ...]  # one name per entry, e.g. "left.x", "right.gripper"


@dataclass(frozen=True)
class ObservationSpec:
    """Shapes and entry names of an observation."""

    state_names: tuple[str, ...]  # one name per entry of Observation.state
    privileged_names: tuple[str, ...]  # one name per entry of Observation.privileged
    cameras: dict[str, tuple[int, int, int]]  # camera name -> image shape (H, W, 3); empty when cameras are off

    @property
    def state_dim(self) -> int:
        """Length of ``Observation.state``."""
        return len(self.state_names)

    @property
    def privileged_dim(self) -> int:
        """Length of ``Observation.privileged``."""
        return len(self.privileged_names)


@dataclass
class Observation:
    """One observation: proprioception, privileged state, camera frames and their times."""

    state: np.ndarray  # float32 proprioception, ObservationSpec.state_names
    privileged: np.ndarray  # float32 object poses etc., ObservationSpec.privileged_names
    t_sim: float  # simulation (or robot) time of state and privileged (seconds)
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> uint8 HxWx3
    image_times: dict[str, float] = field(default_factory=dict)  # camera -> time the frame shows (seconds)

    def to_dict(self) -> dict[str, Any]:
        """What a policy consumes: ``{"state", "privileged", "images"}``."""
        return {"state": self.state, "privileged": self.privileged, "images": self.images}


@dataclass(frozen=True)
class AppliedAction:
    """The action actually applied after clipping, with what the clipping changed."""

    action: np.ndarray  # float32 (14,) command sent to the controller
    position_clipped: tuple[bool, bool]  # per arm: the target position was outside the workspace
    gripper_clipped: tuple[bool, bool]  # per arm: the gripper command was outside [0, 1]
    requested: np.ndarray  # float32 (14,) the action as requested

    @property
    def clipped(self) -> bool:
        """True when any part of the requested action was changed."""
        return any(self.position_clipped) or any(self.gripper_clipped)


@dataclass(frozen=True)
class TaskState:
    """Where the episode stands in the task."""

    subtask: int  # index of the sub-task being attempted (== n_subtasks once all are done)
    progress: int  # number of sub-tasks completed in order
    n_subtasks: int  # number of sub-tasks of the task
    subtask_names: tuple[str, ...]  # name of every sub-task, in order
    success: bool  # all sub-tasks completed
    failed: bool  # an irrecoverable failure happened
    failure_reason: str | None = None  # what failed, e.g. "white_block fell off the table"

    @property
    def done(self) -> bool:
        """The episode cannot continue meaningfully: success or irrecoverable failure."""
        return self.success or self.failed


class Backend(abc.ABC):
    """A bimanual robot (simulated or real) driven by end-effector targets at ``control_hz``."""

    @abc.abstractmethod
    def connect(self) -> None:
        """Acquire the robot (or start the simulator and its render process)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release everything ``connect`` acquired; safe to call twice."""

    @property
    @abc.abstractmethod
    def is_connected(self) -> bool:
        """True between ``connect()`` and ``close()``."""

    @abc.abstractmethod
    def reset(self, seed: int | None = None) -> Observation:
        """Start a new episode (randomised from ``seed``) and return its first observation."""

    @abc.abstractmethod
    def observe(self) -> Observation:
        """The current observation, without advancing time."""

    @abc.abstractmethod
    def act(self, action: np.ndarray) -> AppliedAction:
        """Apply a 14-D action for one control period; returns it after clipping.

        Raises ``InvalidAction`` for a wrong shape or non-finite entries (nothing is applied).
        """

    @property
    @abc.abstractmethod
    def observation_spec(self) -> ObservationSpec:
        """Shapes and names of the observation."""

    @property
    @abc.abstractmethod
    def action_spec(self) -> ActionSpec:
        """Shape, bounds and names of the action."""

    @property
    @abc.abstractmethod
    def camera_names(self) -> tuple[str, ...]:
        """Names of the cameras that ``observe()`` returns images for."""

    @abc.abstractmethod
    def camera_intrinsics(self, name: str) -> CameraIntrinsics:
        """Intrinsics of camera ``name``; ``UnknownCamera`` if there is none."""

    @abc.abstractmethod
    def task_state(self) -> TaskState:
        """Current sub-task, progress, success and irrecoverable failure."""

    @property
    @abc.abstractmethod
    def control_hz(self) -> float:
        """Control rate (Hz): one ``act`` call advances time by ``1 / control_hz``."""

    operator_resume = False  # True: after connect() and after a fault nothing moves until resume()

    def hold_reason(self) -> str | None:
        """Why the robot will not move until the operator resumes it (start-up, a fault); None: it may move.

        Read from any thread (the station's snapshot shows it); a simulator is never held.
        """
        return None

    def resume(self) -> None:
        """The operator's go-ahead: let a held robot move again (a simulator has nothing to do)."""

    @abc.abstractmethod
    def current_action(self) -> np.ndarray:
        """The 14-D action that holds the tools where they are now, with the current gripper commands.

        The station starts each episode from it (no jump when the first command is applied) and
        shows the tools with it before the first episode.
        """


@dataclass(frozen=True)
class ToolPose:
    """A tool (end effector) pose in the world frame, as a 3D view draws it."""

    position: tuple[float, float, float]  # world position (m)
    wxyz: tuple[float, float, float, float]  # world orientation, unit quaternion, scalar first


class RobotView(abc.ABC):
    """What a view of the robot needs beyond the observation: its model, joints and tool poses.

    The station loop reads it on the control thread and puts what it returns into its snapshot
    (``rac_core.station.StationSnapshot``), so a UI draws the robot from snapshots and never
    touches the backend. A backend without a 3D model has no view (the snapshot then carries none).
    """

    @property
    @abc.abstractmethod
    def model(self) -> Any:
        """The scene model a 3D view draws (a ``mujoco.MjModel``); ``joint_positions`` index it."""

    @abc.abstractmethod
    def joint_positions(self) -> np.ndarray:
        """The model's generalized positions now (``qpos``: joint angles in rad, free bodies' poses)."""

    @abc.abstractmethod
    def tool_poses(self, action: np.ndarray) -> tuple[ToolPose, ...]:
        """World poses of the end-effector targets of a 14-D ``action``, one per arm in ``ARMS`` order."""


def action_array(action: Any) -> np.ndarray:
    """The action as a float64 (14,) array, NaN and inf let through, or ``InvalidAction`` saying
    what shape was expected. The safety filter reads actions with it (it turns a non-finite one
    into a hold); ``validate_action`` adds the finiteness a backend needs."""
    try:
        arr = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidAction(f"action must be a numeric array of shape ({ACTION_DIM},): {exc}") from exc
    if arr.shape != (ACTION_DIM,):
        raise InvalidAction(
            f"action must have shape ({ACTION_DIM},) = 2 arms x [x, y, z, rx, ry, rz, gripper], got {arr.shape}",
            expected=(ACTION_DIM,),
            got=arr.shape,
        )
    return arr


def validate_action(action: Any) -> np.ndarray:
    """The action as a finite float64 (14,) array, or ``InvalidAction`` saying what was expected."""
    arr = action_array(action)
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise InvalidAction(
            f"action must be finite; entries {bad.tolist()} are not", expected="finite", entries=bad.tolist()
        )
    return arr
