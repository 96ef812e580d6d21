"""Task ``bimanual-assembly``: three ordered sub-tasks, their success detectors and the failure detector.

1. ``insert_block``: the white block stands inside the blue socket (3 mm clearance per side),
   released by the gripper.
2. ``seat_cap``: the pink cap sits on the protruding top of the white block, released.
3. ``place_on_platform``: the assembled workpiece rests on the green platform, released.

The blue socket and the platform are out of the right arm's reach, the pink cap out of the
left arm's, so neither arm can finish alone: the left arm brings the socket to the middle and
holds it while the right arm inserts the block and seats the cap, then the left arm carries the
workpiece onto the platform.

Every detector is a pure function of the physics state, so tests construct states directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rac_core.backend import TaskState
from rac_core.se3 import vector_norm
from rac_core.sim import scene
from rac_core.sim.physics import OBJECTS, Physics, yaw_quat

TASK_NAME = "bimanual-assembly"
SUBTASKS = ("insert_block", "seat_cap", "place_on_platform")

INSERT_TOL_XY = 0.006  # block centre within this of the socket axis (m); clearance is 3 mm
SEAT_TOL_Z = 0.006  # seated heights within this (m)
UPRIGHT_COS = float(np.cos(np.radians(10.0)))  # tilt tolerated for "upright" (10 degrees)
REST_SPEED = 0.05  # an object faster than this is not at rest (m/s)
PLATFORM_TOP = 2 * scene.PLATFORM_HALF[2]  # height of the platform's top face (m)
OFF_TABLE_Z = -0.03  # below this an object has left the table top (m)
REACH_MARGIN = 0.06  # objects beyond reach + this are out of reach (m)
LOCK_SECONDS = 0.5  # arms touching each other this long count as a collision lock (s)


@dataclass(frozen=True)
class Randomization:
    """Initial object poses: nominal (x, y, yaw) in the world frame and uniform half-ranges."""

    socket: tuple[float, float, float] = (0.38, 0.24, 0.0)  # blue socket centre (m, m, rad)
    block: tuple[float, float, float] = (0.36, -0.16, 0.0)  # white block centre (m, m, rad)
    cap: tuple[float, float, float] = (0.50, -0.28, 0.0)  # pink cap centre (m, m, rad)
    xy_range: float = 0.03  # +- position range (m)
    socket_yaw_range: float = 0.25  # +- yaw range of the socket (rad)
    part_yaw_range: float = 0.6  # +- yaw range of block and cap (rad)


def _rel(phys: Physics, child: str, parent: str) -> tuple[np.ndarray, np.ndarray]:
    """Position and rotation of ``child``'s frame in ``parent``'s frame."""
    pc, rc = phys.object_pose(child)
    pp, rp = phys.object_pose(parent)
    return rp.T @ (pc - pp), rp.T @ rc


def upright(rot: np.ndarray) -> bool:
    """The frame's z axis is within 10 degrees of world up."""
    return bool(rot[2, 2] > UPRIGHT_COS)


def block_in_socket(phys: Physics) -> bool:
    """The white block stands on the floor of the blue socket's cavity, seen in the socket's frame
    (the socket itself may be tilted, as it is while carried)."""
    p, r = _rel(phys, "white_block", "blue_socket")
    return bool(
        abs(p[0]) < INSERT_TOL_XY
        and abs(p[1]) < INSERT_TOL_XY
        and abs(p[2] - (scene.SOCKET_FLOOR + scene.BLOCK_HALF[2])) < SEAT_TOL_Z
        and r[2, 2] > UPRIGHT_COS
    )


def block_inserted(phys: Physics) -> bool:
    """The white block stands on the floor of the blue socket's cavity, the socket upright."""
    _, rs = phys.object_pose("blue_socket")
    return upright(rs) and block_in_socket(phys)


def cap_seated(phys: Physics) -> bool:
    """The pink cap's cavity is over the block's top and its top plate rests on it."""
    p, r = _rel(phys, "pink_cap", "white_block")
    return bool(
        abs(p[0]) < INSERT_TOL_XY
        and abs(p[1]) < INSERT_TOL_XY
        and abs(p[2] - (scene.BLOCK_HALF[2] - scene.CAP_DEPTH)) < SEAT_TOL_Z
        and r[2, 2] > UPRIGHT_COS
    )


def workpiece_assembled(phys: Physics) -> bool:
    """The block is inserted in the socket and the cap seated on the block."""
    return block_inserted(phys) and cap_seated(phys)


def socket_over_platform(phys: Physics) -> bool:
    """The blue socket's base lies within the platform's top face in x and y (at any height)."""
    p, _ = phys.object_pose("blue_socket")
    d = np.abs(p[:2] - scene.PLATFORM_POS)
    margin = scene.SOCKET_INNER + scene.WALL
    return bool(d[0] < scene.PLATFORM_HALF[0] - margin + 0.01 and d[1] < scene.PLATFORM_HALF[1] - margin + 0.01)


def socket_on_platform(phys: Physics) -> bool:
    """The blue socket stands upright with its whole base on the platform."""
    p, r = phys.object_pose("blue_socket")
    return bool(socket_over_platform(phys) and abs(p[2] - PLATFORM_TOP) < SEAT_TOL_Z and upright(r))


def at_rest(phys: Physics, *names: str) -> bool:
    """All the named objects move slower than ``REST_SPEED``."""
    return all(vector_norm(phys.object_velocity(n)) < REST_SPEED for n in names)


def subtask_success(phys: Physics, k: int) -> bool:
    """Success detector of sub-task ``k`` (0-based) from the current physics state."""
    if k == 0:
        return (
            block_inserted(phys)
            and not phys.arm_touches_object("right", "white_block")
            and at_rest(phys, "white_block")
        )
    if k == 1:
        return (
            workpiece_assembled(phys)
            and not phys.arm_touches_object("right", "pink_cap")
            and at_rest(phys, "pink_cap")
        )
    if k == 2:
        return (
            workpiece_assembled(phys)
            and socket_on_platform(phys)
            and not any(phys.arm_touches_object("left", n) for n in OBJECTS)
            and at_rest(phys, *OBJECTS)
        )
    raise ValueError(f"sub-task index must be in 0..{len(SUBTASKS) - 1}, got {k}")


def _horizontal_distance(p: np.ndarray, arm: str) -> float:
    return vector_norm(p[:2] - scene.ARM_BASES[arm][:2])


def failure_reason(phys: Physics, lock_time: float = 0.0) -> str | None:
    """Why the episode cannot be completed any more, or ``None``.

    ``lock_time`` is how long (s) the arms have been touching each other without a break.
    """
    cx, cy = scene.TABLE_CENTER
    tx, ty = scene.TABLE_HALF
    reach = scene.ARM_REACH + REACH_MARGIN
    positions = {name: phys.object_position(name) for name in OBJECTS}
    for name, p in positions.items():
        x, y, z = p.tolist()
        if z < OFF_TABLE_Z or abs(x - cx) > tx or abs(y - cy) > ty:
            return f"{name} fell off the table"
    for name, p in positions.items():
        if name == "blue_socket":
            if _horizontal_distance(p, "left") > reach:
                return "blue_socket is out of the left arm's reach"
        elif min(_horizontal_distance(p, a) for a in scene.ARMS) > reach:
            return f"{name} is out of reach of both arms"
    if lock_time >= LOCK_SECONDS:
        return f"arms in a collision lock for {lock_time:.2f} s"
    return None


class BimanualAssemblyTask:
    """Episode bookkeeping: initial poses, progress latched in order, failure with a reason."""

    name = TASK_NAME
    subtask_names = SUBTASKS

    def __init__(self, randomization: Randomization | None = None) -> None:
        self.randomization = randomization or Randomization()
        self.progress = 0
        self.failure: str | None = None
        self.lock_time = 0.0

    def initialize_episode(self, phys: Physics, rng: np.random.Generator) -> None:
        """Arms home and the three objects at poses drawn from ``rng``."""
        rz = self.randomization
        phys.reset_home()
        u = lambda r: float(rng.uniform(-r, r))  # noqa: E731
        sx, sy, syaw = rz.socket
        bx, by, byaw = rz.block
        kx, ky, kyaw = rz.cap
        socket = (sx + u(rz.xy_range), sy + u(rz.xy_range), syaw + u(rz.socket_yaw_range))
        block = (bx + u(rz.xy_range), by + u(rz.xy_range), byaw + u(rz.part_yaw_range))
        cap = (kx + u(rz.xy_range), ky + u(rz.xy_range), kyaw + u(rz.part_yaw_range))
        phys.set_object_pose("blue_socket", np.array([socket[0], socket[1], 0.0]), yaw_quat(socket[2]))
        phys.set_object_pose("white_block", np.array([block[0], block[1], scene.BLOCK_HALF[2]]), yaw_quat(block[2]))
        phys.set_object_pose("pink_cap", np.array([cap[0], cap[1], 0.0]), yaw_quat(cap[2]))
        phys.forward()
        self.progress = 0
        self.failure = None
        self.lock_time = 0.0

    def update(self, phys: Physics, dt: float) -> None:
        """Advance the bookkeeping after ``dt`` seconds of physics."""
        if self.failure is not None:
            return
        self.lock_time = self.lock_time + dt if phys.arms_touching() else 0.0
        while self.progress < len(SUBTASKS) and subtask_success(phys, self.progress):
            self.progress += 1
        if self.progress < len(SUBTASKS):
            self.failure = failure_reason(phys, self.lock_time)

    def state(self) -> TaskState:
        """The current ``TaskState``."""
        n = len(SUBTASKS)
        return TaskState(
            subtask=min(self.progress, n),
            progress=self.progress,
            n_subtasks=n,
            subtask_names=SUBTASKS,
            success=self.progress >= n,
            failed=self.failure is not None,
            failure_reason=self.failure,
        )
