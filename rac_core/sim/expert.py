"""Scripted expert for ``bimanual-assembly``: a reactive waypoint planner over the privileged state.

Each call reads the tool poses and gripper openings (``Observation.state``) and the object
poses (``Observation.privileged``), decides per arm which step of the current sub-task it is in
(approach, descend, grasp, carry, align, insert/seat/place, release, retract) from geometric
tests on that state, and moves a commanded tool target towards that step's goal with speed and
acceleration limits. Because the step is re-derived every call, the expert can take over from
any reasonable state of a sub-task ("correct from here"). ``recover_action`` drives the arms back
to the start poses of the current sub-task (the in-distribution region demos start it from).

``noise`` (0 = none, 1 = the default for diverse demonstrations) perturbs grasp points, heights,
speeds and hover points once per episode, drawn from ``seed``. There is no per-tick jitter: it
would only be label noise for a policy that imitates the expert.

What goes wrong in a policy's hands is undone the way an operator would undo it: a part lying on
its side or upside down is picked up and stood up on a free spot of the table (``_stand_up``); a
part held tilted in the pads is put down there and grasped again; a later sub-task whose earlier
work came undone (the block out of the socket, the cap off) redoes it, taking the cap off a block
that has to be set right; the left arm waits while the right one works where it is going
(``_yield``). ``recover_action`` lets go of what an arm holds before it retreats (``_let_go``).

A part that goes into a cavity (the block into the socket, the cap over the block) is pushed
down until it is seated, held there closed for ``SEAT_DWELL_S`` and only then released, so
demonstrations show the state "seated, gripper still closed" and the decision to open in it
(opening as soon as the part is inside the cavity left that state to a handful of frames).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from rac_core.backend import ARMS, Observation, TaskState
from rac_core.sim import scene
from rac_core.sim.env import STATE_NAMES, SimBackend, mat_to_rotvec, rotvec_to_mat
from rac_core.sim.physics import OBJECTS, quat_to_mat, yaw_of
from rac_core.sim.task import INSERT_TOL_XY, PLATFORM_TOP, SEAT_TOL_Z, UPRIGHT_COS

S = {n: i for i, n in enumerate(STATE_NAMES)}
HOME_TCP = scene.tcp_forward_kinematics(scene.HOME_Q)[0]  # home tool position in each base frame (m)
HANDLE_OFFSET = np.array([0.0, scene.SOCKET_INNER + scene.WALL + scene.HANDLE_HALF[1] + 0.01, scene.HANDLE_HALF[2] + 0.004])
# (grasp point on the handle: 1 cm beyond its middle, away from the socket, to keep the wrists apart)
ASSEMBLY_XY = np.array([0.42, 0.0])  # where the left arm holds the socket for assembly (m, world)
CARRY_Z = 0.21  # tool height while carrying parts over the table (m)
SAFE_Z = 0.17  # tool height recovery rises to before moving sideways (m)
SEATED_TOL_Z = 0.0025  # a part this close above its seat counts as seated (m)
SEAT_DWELL_S = 0.1  # how long a seated part is held closed before the gripper opens (s)
# How far off a held part may be (centre from the target's axis, yaw from square) when the expert
# starts lowering it into a cavity: the rims' lead-in guides in what the 3 mm clearance alone
# would stop, so with one the expert lowers sooner instead of aligning to a millimetre first.
LOWER_TOL_XY = 0.005 if scene.LEAD_IN > 0 else 0.0015  # (m)
LOWER_TOL_YAW = 0.08 if scene.LEAD_IN > 0 else 0.02  # (rad)
# A tool moving at speed v trails the target this expert commands by about v times this lag (the
# IK and joint servos; measured on demonstrations: 0.042 s right arm, 0.046 s left, median).
SERVO_LAG_S = 0.045
OPEN_WIDTH = 0.075  # a gripper opened at least this wide holds nothing (m; fully open is 0.087)
# A part held tilted further than this from the tool's axis is put down and grasped again: it
# would not go into a cavity, and it tilts further as it is carried (rad)
HELD_TILT = np.radians(12.0)
LYING_TILT = np.radians(45.0)  # a part whose axis is further than this from vertical lies on its side (rad)
# Where the right arm puts down a part it takes out of the way or stands up (m, world), in order of
# preference: the first with no other object near is used. All lie on the right arm's side of the
# table, clear of the assembly point, where its wrist turns a part without nearing a joint limit.
SET_DOWN_SPOTS = np.array([[0.40, -0.15], [0.34, -0.22], [0.46, -0.21], [0.40, -0.28]])
SPOT_CLEARANCE = 0.10  # another object's centre this close to a spot makes it taken (m)
STAND_UP_Z = 0.13  # tool height at which the expert turns a part it stands up (m)
STAND_LOWER_S = 2.0  # lowering a stood-up part longer than this, it is let go once its bottom is near the table (s)
# A tool-down turn by d about the vertical turns the arm's last joint by about -d. The policy can
# leave that joint wound most of a revolution: a yaw the expert picks, and the other one half a
# turn from it that closes the pads on the same faces, is one that leaves the joint at least this
# far inside its limits, else the other way round (rad)
WRIST_MARGIN = 0.4
STAND_TURN_SPEED = 0.8  # rad/s of the tool while it turns a part to stand it up (slower than its usual turns)
REST_GAP = 0.004  # a held part whose lowest point is this close above the table rests on it (m)
# recovering, the right arm carries its part aside rather than lower it closer than this to the left
# tool (m): there its palm meets the left gripper (the expert inserts the block 80-83 mm from it)
SET_DOWN_APART_XY = 0.075
YIELD_XY = 0.12  # the right arm working this close to the left arm's tool or goal makes the left one wait (m)
BLOCKED_Z = 0.006  # a tool this far above the target it is lowered to is blocked: what it holds rests (m)
# a part lowered onto a free spot of the table rests there once blocked only this low: higher, the
# arm is what stops it, and opening would drop it (m)
ON_TABLE_Z = 0.015
_SOCKET_HEIGHT = scene.SOCKET_FLOOR + scene.SOCKET_DEPTH
# across the pads, tool down (m)
GRASP_WIDTH = {"white_block": 2 * scene.BLOCK_HALF[0], "pink_cap": 2 * scene.OUTER_HALF}
STAND_WIDTH = GRASP_WIDTH  # across the pads when grasped lying, across its axis (m): square sections
SHORT_NAME = {"white_block": "block", "pink_cap": "cap", "blue_socket": "socket"}  # in the expert's step names
HOLD_WIDTH = {**GRASP_WIDTH, "blue_socket": 2 * scene.HANDLE_HALF[0]}  # what the pads close to on each part (m)
# Each task object as boxes in its own frame, (centre, half sizes) (m); the first is its body, the
# socket's second its handle
PART_BOXES = {
    "white_block": ((np.zeros(3), np.array(scene.BLOCK_HALF)),),
    "pink_cap": ((np.array([0.0, 0.0, scene.CAP_HEIGHT / 2]),
                  np.array([scene.OUTER_HALF, scene.OUTER_HALF, scene.CAP_HEIGHT / 2])),),
    "blue_socket": ((np.array([0.0, 0.0, _SOCKET_HEIGHT / 2]),
                     np.array([scene.OUTER_HALF, scene.OUTER_HALF, _SOCKET_HEIGHT / 2])),
                    (np.array([0.0, scene.OUTER_HALF + scene.HANDLE_HALF[1], HANDLE_OFFSET[2]]),
                     np.array(scene.HANDLE_HALF))),
}


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def _down_yaw(rot: np.ndarray) -> float:
    """Yaw of the tool-down rotation nearest to tool rotation ``rot`` (its axis turned straight down)."""
    z = rot[:, 2]
    cross = np.cross(z, np.array([0.0, 0.0, -1.0]))
    n = float(np.linalg.norm(cross))
    down = rot if n < 1e-9 else pin.exp3(cross / n * float(np.arctan2(n, -z[2]))) @ rot
    return float(mat_to_rotvec(down)[2])


def _nearest_equiv(a: float, ref: float, period: float) -> float:
    """The angle equivalent to ``a`` modulo ``period`` that is nearest to ``ref``."""
    return float(ref + ((a - ref + period / 2) % period) - period / 2)


@dataclass
class _Arm:
    """Commanded target of one arm."""

    pos: np.ndarray | None = None  # world position (m)
    rot: np.ndarray | None = None  # world rotation matrix
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))  # commanded velocity (m/s)
    grip: float = 0.0  # gripper command
    step: str = "idle"  # current step, for display and hysteresis
    dwell: int = 0  # consecutive calls spent in the current step
    # the part being stood up was grasped tilted, tool down by its top (``_regrasp``), not across its
    # axis as ``_stand_up`` grasps a part lying down: it is held while ``held_part`` says so
    stand_in_hand: bool = False


@dataclass(frozen=True)
class Goal:
    """Where one arm should go next: world position, yaw of the tool-down orientation, gripper, speed."""

    pos: np.ndarray
    yaw: float
    grip: float
    speed: float = 0.25  # m/s
    step: str = ""
    rot: np.ndarray | None = None  # world tool rotation, when the tool is not to point down (overrides yaw)
    rot_speed: float | None = None  # rad/s of the commanded rotation (None: the expert's max_rot_speed)


@dataclass(frozen=True)
class EpisodeResult:
    """Outcome of one headless expert episode."""

    seed: int
    success: bool
    progress: int
    ticks: int
    seconds: float  # simulated seconds
    failure_reason: str | None
    subtask_ticks: tuple[int, ...]  # tick at which each completed sub-task finished


class WorldView:
    """Tool and object poses in the world frame, parsed from an observation's state and privileged vectors."""

    def __init__(self, obs: Observation) -> None:
        st, pv = np.asarray(obs.state, dtype=float), np.asarray(obs.privileged, dtype=float)
        self.tcp_pos, self.tcp_rot, self.tcp_vel, self.tcp_angvel, self.opening = {}, {}, {}, {}, {}
        for arm in ARMS:
            i = S[f"{arm}.ee_pos.x"]
            self.tcp_pos[arm] = st[i : i + 3] + scene.ARM_BASES[arm]
            self.tcp_rot[arm] = rotvec_to_mat(st[i + 3 : i + 6])
            v = S[f"{arm}.ee_linvel.x"]
            self.tcp_vel[arm] = st[v : v + 3]
            self.tcp_angvel[arm] = st[v + 3 : v + 6]  # ee_angvel follows ee_linvel (world axes, rad/s)
            self.opening[arm] = float(st[S[f"{arm}.gripper_opening"]])
        self.obj_pos, self.obj_rot = {}, {}
        for k, name in enumerate(OBJECTS):
            b = 10 * k
            self.obj_pos[name] = pv[b : b + 3]
            self.obj_rot[name] = quat_to_mat(pv[b + 3 : b + 7])

    def yaw(self, name: str) -> float:
        """Heading of an object's x axis (rad)."""
        return yaw_of(self.obj_rot[name])

    def tcp_yaw(self, arm: str) -> float:
        """Yaw of a tool relative to the tool-down reference (rad)."""
        return float(mat_to_rotvec(self.tcp_rot[arm])[2])

    def handle(self) -> np.ndarray:
        """World position of the middle of the blue socket's handle."""
        return self.obj_pos["blue_socket"] + self.obj_rot["blue_socket"] @ HANDLE_OFFSET

    def centre(self, name: str) -> np.ndarray:
        """World position of the middle of an object's body (``PART_BOXES``)."""
        return self.obj_pos[name] + self.obj_rot[name] @ PART_BOXES[name][0][0]

    def tilt(self, name: str) -> float:
        """Angle between an object's z axis and world up (rad): 0 upright, pi/2 on its side, pi upside down."""
        return float(np.arccos(np.clip(self.obj_rot[name][2, 2], -1.0, 1.0)))

    def top(self, name: str) -> float:
        """Height of the highest point of an object's body (m)."""
        c, half = PART_BOXES[name][0]
        r = self.obj_rot[name]
        return float((self.obj_pos[name] + r @ c)[2] + np.abs(r[2]) @ half)

    def bottom(self, name: str) -> float:
        """Height of the lowest point of an object's body (m)."""
        c, half = PART_BOXES[name][0]
        r = self.obj_rot[name]
        return float((self.obj_pos[name] + r @ c)[2] - np.abs(r[2]) @ half)

    def gap(self, name: str, point: np.ndarray) -> float:
        """Distance from ``point`` to the nearest of an object's boxes (0 inside one) (m)."""
        r, p = self.obj_rot[name], self.obj_pos[name]
        local = r.T @ (point - p)
        return min(float(np.linalg.norm(np.maximum(np.abs(local - c) - half, 0.0))) for c, half in PART_BOXES[name])

    def held_part(self, arm: str) -> str | None:
        """The object between the pads of ``arm`` when they are closed on something, or ``None``."""
        if not 0.008 < self.opening[arm] < OPEN_WIDTH:
            return None
        here = self.tcp_pos[arm]
        near = [name for name in OBJECTS if self.gap(name, here) < 0.012]
        # the cap over the block surrounds the block's top: the opening tells which of them is held
        return min(near, key=lambda name: abs(self.opening[arm] - HOLD_WIDTH[name]), default=None)

    def in_gripper(self, arm: str, point: np.ndarray, width: float, tol_xy: float = 0.015, tol_z: float = 0.02) -> bool:
        """``point`` lies between the pads of ``arm`` and the pads are closed on something ``width`` wide."""
        local = self.tcp_rot[arm].T @ (point - self.tcp_pos[arm])
        return bool(
            abs(local[0]) < tol_xy
            and abs(local[1]) < tol_xy
            and abs(local[2]) < tol_z
            and width - 0.012 < self.opening[arm] < width + 0.004
        )


def _tool_down(yaw: float) -> np.ndarray:
    """The rotation of a tool pointing down, turned ``yaw`` about the vertical (the tool-down reference)."""
    return rotvec_to_mat(np.array([0.0, 0.0, yaw]))


def _tools_apart(w: WorldView) -> float:
    """Horizontal distance between the two tools (m)."""
    return float(np.linalg.norm(w.tcp_pos["left"][:2] - w.tcp_pos["right"][:2]))


class ScriptedExpert:
    """Completes the current sub-task from the current state; can also recover to its start region.

    ``backend`` is the ``SimBackend`` whose task state tells the current sub-task (``act`` also
    accepts an explicit ``subtask``). ``act(obs)`` returns the 14-D action for one control period.
    """

    def __init__(self, backend: SimBackend, noise: float = 0.0, seed: int | None = None) -> None:
        self.backend = backend
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)
        self.arms = {arm: _Arm() for arm in ARMS}
        self.dt = 1.0 / backend.control_hz
        self.max_accel = 1.2  # m/s^2 of the commanded target
        self.max_rot_speed = 1.5  # rad/s of the commanded target
        self._draw_episode_noise()

    # --- noise ---------------------------------------------------------------------------------
    def _draw_episode_noise(self) -> None:
        n, r = self.noise, self.rng
        self.grasp_offset = {k: r.uniform(-1, 1, 2) * 0.004 * n for k in ("block", "cap", "handle")}
        self.approach_dz = r.uniform(0.06, 0.06 + 0.05 * n)
        self.speed_scale = float(np.clip(1.0 + r.uniform(-0.3, 0.3) * n, 0.5, 1.5))
        self.hover = r.uniform(-1, 1, 2) * 0.03 * n

    def reset(self, seed: int | None = None) -> None:
        """Forget the commanded targets (new episode); redraw the noise from ``seed`` if given."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.arms = {arm: _Arm() for arm in ARMS}
        self._draw_episode_noise()

    def correct_from_here(self) -> None:
        """Take over from whatever state the arms are in: the next ``act`` starts at the actual poses."""
        self.arms = {arm: _Arm() for arm in ARMS}

    def take_over(self, obs: Observation) -> None:
        """Start driving from ``obs``'s state as if this expert had driven there.

        Its commanded targets belong to the trajectory it drove, and a state someone else drove to
        has none: they are taken from the tools' observed motion, as they stand on a demonstration
        (each target leads its tool by the tool's velocity times ``SERVO_LAG_S``, moving at that
        velocity; the yaw likewise by the angular velocity). The next ``act`` then accelerates
        towards its goals within the expert's limits, so its actions continue the robot's motion
        smoothly and the ones after it are the expert's own trajectory from here. Step memory
        starts afresh, as in ``correct_from_here`` (which starts the targets at rest instead).

        The commanded rotation starts tool down at the tool's yaw, as every rotation this expert
        commands is (``_tool_down``), not at the tool's observed tilt: a target started there
        loses its tilt only as fast as the yaw still to turn allows, so the labels copied the tilt
        a contact gave the tool, and a policy trained on them learnt to command the tilt it sees
        (issue 26: 33% of the oracle's frames held over 5 mrad; with tool-down targets the dagger
        round's loss fell from 0.031 to 0.016 and its success rose from 0.51 to 0.67).
        """
        w = WorldView(obs)
        self.arms = {arm: _Arm() for arm in ARMS}
        for arm in ARMS:
            c, v = self.arms[arm], w.tcp_vel[arm]
            c.vel = v.copy()
            c.pos = w.tcp_pos[arm] + v * SERVO_LAG_S
            c.rot = _tool_down(w.tcp_yaw(arm) + float(w.tcp_angvel[arm][2]) * SERVO_LAG_S)

    # --- public API ----------------------------------------------------------------------------
    def act(self, obs: Observation | None = None, subtask: int | None = None) -> np.ndarray:
        """Action (14-D) that advances the current sub-task from ``obs`` (default: observe the backend)."""
        obs = obs if obs is not None else self.backend.observe()
        k = self._subtask(subtask)
        w = WorldView(obs)
        goals = self.plan(w, k)
        return self._track(w, goals)

    def recover_action(self, obs: Observation | None = None, subtask: int | None = None) -> np.ndarray:
        """Action (14-D) driving the arms back towards the start region of the current sub-task.

        An arm whose start pose holds nothing first lets go of what it holds, as an operator
        would: it lowers the part until it rests (on the table, or in or on what is below it) and
        opens, and only then rises and moves away. Carrying a part to the start pose would lift
        the socket off the table, pull the block out of the socket and drop parts from a height,
        where they land on their side.

        Each tool turns to its start yaw as correction turns it (``_wrist_turn``): the long way
        round, unwinding the last joint, where the short way would take that joint into its
        limit. Turned the short way from a wrist the policy left wound, the IK turned the tool
        with the other joints instead and the arm flailed its way home, contorted.
        """
        obs = obs if obs is not None else self.backend.observe()
        k = self._subtask(subtask)
        w = WorldView(obs)
        goals = {}
        for arm, (pos, yaw) in self.start_poses(w, k).items():
            keep = arm == "left" and k >= 1 and self._holds_socket(w)
            apart = _tools_apart(w)
            if arm == "left" and not keep and self._right_lets_go_beside(w, apart):
                # an opened gripper is wider, and the right one, setting its part down beside it,
                # slides along the socket's lead-in into it: hold on until the right has let go
                goals[arm] = Goal(w.tcp_pos["left"].copy(), w.tcp_yaw("left"), 1.0, 0.05, "recover_hold")
                continue
            g = None if keep else self._let_go(w, arm, "recover")
            if arm == "left" and g is None and apart < YIELD_XY:
                # the arms are close: the right one leaves first (both rising side by side lock them together)
                g = Goal(w.tcp_pos["left"].copy(), w.tcp_yaw("left"), float(keep), 0.05, "recover_yield")
            if g is None:
                here, grip = w.tcp_pos[arm], float(keep)
                # (a wound wrist: the long way)
                yaw = w.tcp_yaw(arm) + self._wrist_turn(w, arm, _wrap(yaw - w.tcp_yaw(arm)))
                if np.linalg.norm(here[:2] - pos[:2]) > 0.03 and here[2] < SAFE_Z - 0.01 and pos[2] >= SAFE_Z - 0.05:
                    g = Goal(np.array([here[0], here[1], SAFE_Z]), yaw, grip, 0.2, "recover_rise")
                else:
                    g = Goal(pos, yaw, grip, 0.25, "recover_move")
            goals[arm] = g
        return self._track(w, goals)

    def _right_lets_go_beside(self, w: WorldView, apart: float) -> bool:
        """The right arm, close to the left one, still closes on something while the left has not
        begun to open."""
        return (apart < YIELD_XY and w.opening["right"] < OPEN_WIDTH and w.opening["left"] < OPEN_WIDTH
                and self.arms["left"].step != "recover_release")

    def _close_to_left(self, w: WorldView) -> bool:
        """The right tool is so close to the left one that lowering a part there runs its palm into
        the left gripper: it carries the part aside instead."""
        return _tools_apart(w) < SET_DOWN_APART_XY

    def _over_other(self, w: WorldView, part: str) -> bool:
        """Another object lies under ``part`` (its top below the part's bottom, its centre within a
        part's width), and ``part`` is not lined up with it to go into or onto it."""
        bottom, c = w.bottom(part), w.centre(part)
        for other in OBJECTS:
            if other == part or w.top(other) > bottom + 0.01:
                continue
            if np.linalg.norm(w.centre(other)[:2] - c[:2]) < 2 * scene.OUTER_HALF:
                target = {"white_block": "blue_socket", "pink_cap": "white_block"}.get(part)
                if other != target or np.linalg.norm(w.obj_pos[other][:2] - w.obj_pos[part][:2]) > LOWER_TOL_XY + 0.003:
                    return True
        return False

    def _holds_socket(self, w: WorldView) -> bool:
        """The left gripper holds the socket by its handle, the socket upright."""
        upright = w.obj_rot["blue_socket"][2, 2] > UPRIGHT_COS
        return upright and w.in_gripper("left", w.handle(), 2 * scene.HANDLE_HALF[0])

    def _blocked(self, w: WorldView, arm: str) -> bool:
        """The arm has been lowering for a while, its commanded target is well below the tool and the
        tool no longer goes down: what it lowers rests on something."""
        c = self.arms[arm]
        return (c.pos is not None and c.dwell * self.dt > 0.15 and c.pos[2] < w.tcp_pos[arm][2] - BLOCKED_Z
                and w.tcp_vel[arm][2] > -0.01)

    def _let_go(self, w: WorldView, arm: str, name: str) -> Goal | None:
        """Lower what ``arm`` holds until it rests and open; ``None`` once the gripper is open."""
        if w.opening[arm] >= OPEN_WIDTH:
            return None
        here, yaw = w.tcp_pos[arm], w.tcp_yaw(arm)
        c = self.arms[arm]
        part = w.held_part(arm)
        if part is None or c.step == f"{name}_release":
            return Goal(here.copy(), yaw, 0.0, 0.02, f"{name}_release")
        beside = name == "recover" and arm == "right" and self._close_to_left(w)
        if part in GRASP_WIDTH and (c.step.startswith("aside_") or beside
                                    or (w.bottom(part) >= REST_GAP and self._over_other(w, part))):
            return self._put_aside(w, arm, part, SHORT_NAME[part])  # not onto another part's edge: onto a free spot
        lowering = c.step == f"{name}_set_down"
        # a part let go tilted falls over: lowered with the tool turning down it straightens first
        # (unless it is tilted in the grip, or lies on its side already)
        square = (w.tilt(part) < np.arccos(UPRIGHT_COS) or w.tilt(part) > LYING_TILT
                  or (lowering and c.dwell * self.dt > 1.0))
        if w.bottom(part) < REST_GAP or (lowering and self._blocked(w, arm)):
            if square:
                return Goal(here.copy(), yaw, 0.0, 0.02, f"{name}_release")
            return Goal(here.copy(), yaw, 1.0, 0.02, f"{name}_set_down")  # resting: hold it while the tool turns down
        return Goal(here - np.array([0.0, 0.0, 0.05]), yaw, 1.0, 0.06, f"{name}_set_down")

    def in_start_region(self, subtask: int | None = None, obs: Observation | None = None,
                        pos_tol: float = 0.05, yaw_tol: float = np.radians(15)) -> bool:
        """Both tools within ``pos_tol`` (m) and ``yaw_tol`` (rad) of the sub-task's start poses, tool down."""
        obs = obs if obs is not None else self.backend.observe()
        k = self._subtask(subtask)
        w = WorldView(obs)
        for arm, (pos, yaw) in self.start_poses(w, k).items():
            r = w.tcp_rot[arm]
            if np.linalg.norm(w.tcp_pos[arm] - pos) > pos_tol:
                return False
            if abs(_wrap(w.tcp_yaw(arm) - yaw)) > yaw_tol or r[2, 2] > -np.cos(yaw_tol):
                return False
        return True

    def start_poses(self, w: WorldView, k: int) -> dict[str, tuple[np.ndarray, float]]:
        """Tool (world position, yaw) of each arm at the start of sub-task ``k``.

        Sub-task 0 starts with both arms at home. Later sub-tasks start with the left arm holding
        the socket's handle where it is, the socket standing on the table (or above the handle if
        it is not holding the socket upright) and the right arm at home.
        """
        home = {arm: HOME_TCP + scene.ARM_BASES[arm] for arm in ARMS}
        out = {"left": (home["left"], 0.0), "right": (home["right"], 0.0)}
        if k >= 1:
            handle = w.handle()
            yaw = self._handle_yaw(w, w.tcp_yaw("left"))
            if self._holds_socket(w):  # where it is, the socket standing on the table
                lowered = w.tcp_pos["left"] - np.array([0.0, 0.0, max(w.bottom("blue_socket"), 0.0)])
                out["left"] = (lowered, w.tcp_yaw("left"))
            else:
                out["left"] = (handle + np.array([0, 0, 0.006 + 0.08]), yaw)
        return out

    # --- planning --------------------------------------------------------------------------------
    def _subtask(self, subtask: int | None) -> int:
        if subtask is not None:
            return int(subtask)
        st: TaskState = self.backend.task_state()
        return min(st.subtask, st.n_subtasks - 1)

    def plan(self, w: WorldView, k: int) -> dict[str, Goal]:
        """Goals of both arms for sub-task ``k`` in world ``w``.

        What the right arm does is read from the parts, not only from ``k``: a later sub-task
        whose earlier work came undone (the block pulled out of the socket, the cap fallen off)
        redoes it first, since its success needs the whole assembly.
        """
        if k == 0:
            left = self._left_hold_socket(w)
            right = self._right_insert(w, socket_ready=left.step == "hold")
            left = self._yield(w, left, right)
        elif k == 1 or not (self._block_in_socket(w) and self._cap_on_block(w, seated=True)):
            left = self._left_hold_socket(w)
            ready = left.step == "hold"
            if self._block_in_socket(w):
                right = self._right_seat(w, socket_ready=ready)
            elif self._cap_on_block(w) or (self.arms["right"].step.endswith("_cap")
                                           and w.held_part("right") == "pink_cap"):
                right = self._put_aside(w, "right", "pink_cap", "cap")  # off the block, to set the block right
            else:
                right = self._right_insert(w, socket_ready=ready)
            left = self._yield(w, left, right)
        else:
            right = self._go_home(w, "right")
            right_clear = np.linalg.norm(w.tcp_pos["right"] - (HOME_TCP + scene.ARM_BASES["right"])) < 0.08
            left = self._left_place(w, right_clear)
        return {"left": left, "right": right}

    def _yield(self, w: WorldView, left: Goal, right: Goal) -> Goal:
        """The left arm's goal, or, while the right arm works close to where the left arm is or is
        going (a part lying at the assembly point or on the socket), a pause: one arm at a time
        there, as an operator with two hands does, instead of both reaching into the same place.
        The left arm holding the socket in place for the right arm (``hold``) never pauses."""
        if left.step == "hold" or right.step.startswith(("wait_", "release_", "retract_")):
            return left
        here = w.tcp_pos["left"]
        rt = (w.tcp_pos["right"][:2], right.pos[:2])
        close = min(float(np.linalg.norm(a - b)) for a in rt for b in (here[:2], left.pos[:2]))
        if close > YIELD_XY:
            return left
        if w.held_part("left") is not None:  # holding the socket: stop where it is
            return Goal(here.copy(), w.tcp_yaw("left"), self.arms["left"].grip, 0.05, "yield")
        if here[2] < SAFE_Z - 0.01:  # out of the way: up, then back towards home
            return Goal(np.array([here[0], here[1], SAFE_Z]), w.tcp_yaw("left"), 0.0, 0.15, "yield")
        return Goal(HOME_TCP + scene.ARM_BASES["left"], 0.0, 0.0, 0.2, "yield")

    def _block_in_socket(self, w: WorldView) -> bool:
        """The block stands on the socket's floor, square to it (the task's tolerances)."""
        rs = w.obj_rot["blue_socket"]
        rel = rs.T @ (w.obj_pos["white_block"] - w.obj_pos["blue_socket"])
        return bool(abs(rel[0]) < INSERT_TOL_XY and abs(rel[1]) < INSERT_TOL_XY
                    and abs(rel[2] - (scene.SOCKET_FLOOR + scene.BLOCK_HALF[2])) < SEAT_TOL_Z
                    and (rs.T @ w.obj_rot["white_block"])[2, 2] > UPRIGHT_COS)

    def _cap_on_block(self, w: WorldView, seated: bool = False) -> bool:
        """The cap's cavity is over the block's top (``seated``: resting on it, the task's tolerances)."""
        rb = w.obj_rot["white_block"]
        rel = rb.T @ (w.obj_pos["pink_cap"] - w.obj_pos["white_block"])
        seat_z = scene.BLOCK_HALF[2] - scene.CAP_DEPTH
        if seated:
            return bool(abs(rel[0]) < INSERT_TOL_XY and abs(rel[1]) < INSERT_TOL_XY
                        and abs(rel[2] - seat_z) < SEAT_TOL_Z and (rb.T @ w.obj_rot["pink_cap"])[2, 2] > UPRIGHT_COS)
        # (its cavity facing the block: a block leaning into a cap lying upturned is not capped)
        return bool(abs(rel[0]) < scene.SOCKET_INNER and abs(rel[1]) < scene.SOCKET_INNER
                    and seat_z - 0.005 < rel[2] < scene.BLOCK_HALF[2] and (rb.T @ w.obj_rot["pink_cap"])[2, 2] > 0.0)

    def _handle_yaw(self, w: WorldView, ref: float) -> float:
        # Pads close across the handle, i.e. along the socket's x axis.
        return _nearest_equiv(w.yaw("blue_socket") + np.pi / 2, ref, np.pi)

    def _grasp_goals(self, w: WorldView, arm: str, point: np.ndarray, yaw: float, width: float,
                     name: str) -> Goal | None:
        """Approach, descend and close on ``point``; ``None`` once the part is held."""
        here = w.tcp_pos[arm]
        if w.in_gripper(arm, point, width):
            return None
        cmd = self.arms[arm]
        above = point + np.array([0.0, 0.0, self.approach_dz])
        xy_err = np.linalg.norm(here[:2] - point[:2])
        yaw_err = abs(_wrap(w.tcp_yaw(arm) - yaw))
        if cmd.step == f"close_{name}" and xy_err < 0.01 and abs(here[2] - point[2]) < 0.01:
            return Goal(point, yaw, 1.0, 0.05, f"close_{name}")
        if xy_err < 0.006 and yaw_err < 0.06 and here[2] < above[2] + 0.02:
            if abs(here[2] - point[2]) < 0.004:
                return Goal(point, yaw, 1.0, 0.05, f"close_{name}")
            return Goal(point, yaw, 0.0, 0.12, f"descend_{name}")
        if here[2] < point[2] + 0.03 and xy_err > 0.012:
            # Low and off to the side: rise before moving across, so as not to push the part.
            return Goal(np.array([here[0], here[1], above[2]]), yaw, 0.0, 0.2, f"rise_{name}")
        return Goal(above, yaw, 0.0, 0.3, f"approach_{name}")

    def _left_hold_socket(self, w: WorldView) -> Goal:
        """Grasp the handle, bring the socket to the assembly point with yaw 0, and hold it on the table."""
        handle = w.handle()
        yaw = self._handle_yaw(w, w.tcp_yaw("left") if self.arms["left"].pos is not None else np.pi / 2)
        grasp_pt = handle + np.array([0.0, 0.0, 0.006])
        off = w.obj_rot["blue_socket"] @ np.array([self.grasp_offset["handle"][0], 0.0, 0.0])
        g = self._grasp_goals(w, "left", grasp_pt + off, yaw, 2 * scene.HANDLE_HALF[0], "handle")
        if g is not None:
            return g
        sp = w.obj_pos["blue_socket"]
        s_yaw = w.yaw("blue_socket")
        err_xy = np.linalg.norm(sp[:2] - ASSEMBLY_XY)
        err_yaw = abs(_wrap(s_yaw))
        tcp = w.tcp_pos["left"]
        # Rigid transport: move the tool so that the socket lands at the assembly pose.
        rel = tcp - sp
        rot = pin.exp3(np.array([0.0, 0.0, -s_yaw]))
        goal_xy = ASSEMBLY_XY + (rot @ rel)[:2]
        goal_yaw = w.tcp_yaw("left") - s_yaw
        rest_z = tcp[2] - sp[2]  # tool height when the socket stands on the table
        if err_xy < 0.004 and err_yaw < 0.03:
            return Goal(np.array([goal_xy[0], goal_xy[1], rest_z]), goal_yaw, 1.0, 0.05,
                        "hold" if sp[2] < 0.004 else "lower_socket")
        lift_z = rest_z + 0.015
        if sp[2] < 0.008 and err_xy > 0.01:
            return Goal(np.array([tcp[0], tcp[1], tcp[2] + 0.015]), w.tcp_yaw("left"), 1.0, 0.1, "lift_socket")
        z = lift_z if err_xy > 0.01 else rest_z
        return Goal(np.array([goal_xy[0], goal_xy[1], z]), goal_yaw, 1.0, 0.15, "bring_socket")

    def _aligned_yaw(self, w: WorldView, arm: str, part: str, target_yaw: float) -> float:
        """Tool yaw that turns ``part`` (held by ``arm``) square to ``target_yaw``, pads along the socket's x."""
        tool = w.tcp_yaw(arm)
        offset = tool - w.yaw(part)  # part's heading in the tool, fixed while held
        best = None
        for n in range(4):
            cand = target_yaw + n * np.pi / 2 + offset
            # Prefer the pads closing along the target's x axis (away from the left gripper).
            score = abs(_wrap(2 * (cand - (w.yaw("blue_socket") + np.pi / 2)))) * 10 + abs(_wrap(cand - tool))
            score += 0.0 if self._wrist_room(w, arm, cand) else 100.0  # (the other way round: ``_within_wrist``)
            if best is None or score < best[0]:
                best = (score, cand)
        return _nearest_equiv(best[1], tool, 2 * np.pi)

    def _part_grasp_yaw(self, w: WorldView, part: str) -> float:
        # Any face-aligned yaw; take the one that needs least turning later.
        cands = [w.yaw(part) + n * np.pi / 2 for n in range(4)]
        want = w.yaw("blue_socket") + np.pi / 2
        c = min(cands, key=lambda a: abs(_wrap(2 * (a - want))) * 10 + abs(_wrap(a - 0.0)))
        return _nearest_equiv(c, 0.0, np.pi)

    def _right_insert(self, w: WorldView, socket_ready: bool) -> Goal:
        """Pick the white block and insert it into the socket held by the left arm."""
        bp = w.obj_pos["white_block"]
        sp = w.obj_pos["blue_socket"]
        rs = w.obj_rot["blue_socket"]
        rel = rs.T @ (bp - sp)
        seat_z = scene.SOCKET_FLOOR + scene.BLOCK_HALF[2]
        inside = abs(rel[0]) < 0.006 and abs(rel[1]) < 0.006
        if inside and rel[2] < seat_z + 0.006 and self._releasing("right", "block"):
            return self._release_and_retract(w, "right", "release_block")
        if inside and rel[2] < seat_z + SEATED_TOL_Z:
            return self._hold_seated(w, "right", "block")
        g = self._regrasp(w, "right", "white_block", "block") or self._grasp_part(w, "right", "white_block", "block")
        if g is not None:
            return g
        return self._carry_and_lower(
            w, "right", "white_block", target_xy=sp[:2], target_yaw=w.yaw("blue_socket"),
            bottom_offset=-scene.BLOCK_HALF[2], ready=socket_ready,
            final_bottom_z=sp[2] + scene.SOCKET_FLOOR, entry_z=sp[2] + scene.SOCKET_FLOOR + scene.SOCKET_DEPTH,
            name="block",
        )

    def _right_seat(self, w: WorldView, socket_ready: bool) -> Goal:
        """Pick the pink cap and seat it over the top of the inserted block."""
        cp = w.obj_pos["pink_cap"]
        bp = w.obj_pos["white_block"]
        rb = w.obj_rot["white_block"]
        rel = rb.T @ (cp - bp)
        seat_z = scene.BLOCK_HALF[2] - scene.CAP_DEPTH
        inside = abs(rel[0]) < 0.006 and abs(rel[1]) < 0.006
        if inside and rel[2] < seat_z + 0.005 and self._releasing("right", "cap"):
            return self._release_and_retract(w, "right", "release_cap")
        if inside and rel[2] < seat_z + SEATED_TOL_Z:
            return self._hold_seated(w, "right", "cap")
        g = self._regrasp(w, "right", "pink_cap", "cap") or self._grasp_part(w, "right", "pink_cap", "cap")
        if g is not None:
            return g
        block_top = bp[2] + scene.BLOCK_HALF[2]
        return self._carry_and_lower(
            w, "right", "pink_cap", target_xy=bp[:2], target_yaw=w.yaw("white_block"),
            bottom_offset=0.0, ready=socket_ready,
            final_bottom_z=block_top - scene.CAP_DEPTH, entry_z=block_top, name="cap",
        )

    def _grasp_part(self, w: WorldView, arm: str, part: str, name: str) -> Goal | None:
        """Grasp the block below its top or the cap around its top plate, tool down; ``None`` once held."""
        r = w.obj_rot[part]
        height = scene.BLOCK_HALF[2] - 0.014 if part == "white_block" else 0.026  # grasp point above the origin (m)
        if part == "white_block" and r[2, 2] < 0.0:  # upside down: below its (symmetric) top, the end that is up
            height = -height
        point = w.obj_pos[part] + r @ np.array([self.grasp_offset[name][0], 0.0, height])
        return self._grasp_goals(w, arm, point, self._grasp_yaw(w, arm, part), GRASP_WIDTH[part], name)

    def _wrist_after(self, w: WorldView, arm: str, yaw: float) -> float:
        """About where ``arm``'s last joint ends up once its tool, pointing down, has turned the
        short way to ``yaw`` (rad)."""
        return float(self.backend.physics.joint_positions(arm)[6]) - _wrap(yaw - w.tcp_yaw(arm))

    def _wrist_room(self, w: WorldView, arm: str, yaw: float) -> bool:
        """Turning ``arm``'s tool to ``yaw`` leaves its last joint ``WRIST_MARGIN`` inside its limits."""
        lo, hi = scene.XARM7_LIMITS[6]
        return lo + WRIST_MARGIN < self._wrist_after(w, arm, yaw) < hi - WRIST_MARGIN

    def _wrist_turn(self, w: WorldView, arm: str, turn: float) -> float:
        """The turn about the vertical to command now for a tool-down turn of ``turn`` (rad): all of
        it, or, when that would take the last joint within ``WRIST_MARGIN`` of a limit, at most a
        radian of the way round the other side (each call takes up from the tool's yaw, so the tool
        keeps turning that way until the short turn is the one that leaves room)."""
        lo, hi = scene.XARM7_LIMITS[6]
        if lo + WRIST_MARGIN < float(self.backend.physics.joint_positions(arm)[6]) - turn < hi - WRIST_MARGIN:
            return turn
        return float(np.clip(turn - 2 * np.pi * np.sign(turn), -1.0, 1.0))

    def _within_wrist(self, w: WorldView, arm: str, yaw: float) -> float:
        """``yaw``, or the yaw half a turn from it (the pads on the same faces of a square part),
        whichever ``arm``'s last joint can turn to (``_wrist_room``): the policy can hand over with
        that joint wound near its limit, where turning on the short way stalls it for good."""
        if self._wrist_room(w, arm, yaw):
            return yaw
        other = _nearest_equiv(yaw + np.pi, w.tcp_yaw(arm), 2 * np.pi)
        return other if self._wrist_room(w, arm, other) else yaw

    def _grasp_yaw(self, w: WorldView, arm: str, part: str) -> float:
        """Tool yaw to grasp ``part`` with: ``_part_grasp_yaw``, or for a part leaning further than
        ``HELD_TILT`` (into the socket, against its rim) the face-aligned yaw whose tool x points along
        the lean towards the part's foot, as ``_stand_up`` grasps a lying part: the pads close on the
        faces the lean leaves vertical, and the part held so is stood up in the hand with the last
        joint near its home angle (pointing the tool x at the top, standing it up wound that joint
        half a revolution, into its limit on the turn back for the next grasp)."""
        if w.tilt(part) <= HELD_TILT:
            return self._within_wrist(w, arm, self._part_grasp_yaw(w, part))
        axis = w.obj_rot[part][:, 2]
        foot = float(np.arctan2(-axis[1], -axis[0]))
        return min((w.yaw(part) + n * np.pi / 2 for n in range(4)), key=lambda a: abs(_wrap(a - foot)))

    def _regrasp(self, w: WorldView, arm: str, part: str, name: str) -> Goal | None:
        """Stand up ``part`` if it lies on its side, or put it down and grasp it again if ``arm``
        holds it tilted; ``None`` when neither is needed (or the part is being put down no more)."""
        g = self._stand_up(w, arm, part, name)
        if g is not None:
            return g
        c = self.arms[arm]
        if c.step.startswith("aside_") and c.step.endswith(f"_{name}") and w.opening[arm] < OPEN_WIDTH:
            return self._put_aside(w, arm, part, name)  # finish putting it down
        if w.held_part(arm) == part and self._tilt_in_grip(w, arm, part) > HELD_TILT:
            if w.tilt(part) > HELD_TILT:  # tilted in the world too: stand it up in the hand
                c.stand_in_hand = True
                return self._stand_up(w, arm, part, name, in_hand=True)
            return self._put_aside(w, arm, part, name)
        return None

    def _tilt_in_grip(self, w: WorldView, arm: str, part: str) -> float:
        """Angle between a part's z axis and the tool's axis (pointing up from the pads) (rad)."""
        up = -w.tcp_rot[arm][:, 2]
        return float(np.arccos(np.clip(w.obj_rot[part][:, 2] @ up, -1.0, 1.0)))

    def _free_spot(self, w: WorldView, part: str) -> np.ndarray:
        """The first of ``SET_DOWN_SPOTS`` with no object but ``part`` near it (the farthest if none is free)."""
        others = [w.centre(n)[:2] for n in OBJECTS if n != part]
        clear = [min(float(np.linalg.norm(spot - o)) for o in others) for spot in SET_DOWN_SPOTS]
        free = [i for i, d in enumerate(clear) if d > SPOT_CLEARANCE]
        return SET_DOWN_SPOTS[free[0] if free else int(np.argmax(clear))]

    def _put_aside(self, w: WorldView, arm: str, part: str, name: str) -> Goal:
        """Grasp ``part`` (if not held), carry it to a free spot (``SET_DOWN_SPOTS``), lower it until
        it rests and open."""
        c, tcp, yaw = self.arms[arm], w.tcp_pos[arm], w.tcp_yaw(arm)
        held = w.held_part(arm) == part
        release = Goal(tcp.copy(), yaw, 0.0, 0.02, f"aside_release_{name}")
        opening = w.opening[arm] < OPEN_WIDTH
        if opening and (c.step == release.step or (not held and c.step.startswith("aside_"))):
            return release
        if not held:
            g = self._grasp_part(w, arm, part, name)
            if g is not None:
                return g
        off = self._free_spot(w, part) - w.centre(part)[:2]
        goal_xy = tcp[:2] + off
        lowering = c.step == f"aside_lower_{name}"
        if np.linalg.norm(off) > (0.04 if lowering else 0.015):
            if tcp[2] < CARRY_Z - 0.03 and c.step != f"aside_carry_{name}":
                return Goal(np.array([tcp[0], tcp[1], CARRY_Z]), yaw, 1.0, 0.15, f"aside_lift_{name}")
            return Goal(np.array([goal_xy[0], goal_xy[1], CARRY_Z]), yaw, 1.0, 0.25, f"aside_carry_{name}")
        if w.bottom(part) < REST_GAP or (lowering and self._blocked(w, arm) and w.bottom(part) < ON_TABLE_Z):
            return release
        return Goal(np.array([goal_xy[0], goal_xy[1], tcp[2] - 0.05]), yaw, 1.0, 0.08, f"aside_lower_{name}")

    def _pitch_dir(self, arm: str, point: np.ndarray) -> np.ndarray:
        """Horizontal direction (unit) in which ``arm``'s tool points while it holds a part turned on
        its side over ``point``: across the arm's reach, a quarter turn from the direction away from
        its base, towards the arm's own side of the table (anticlockwise for the right arm, mirrored
        for the left), so that its hand and forearm stay out of the middle where the other arm
        works. Pointing straight away from the base runs joint 6 into its limit near the table;
        across, every joint keeps about a radian from its limits over the part's side of the table."""
        d = (point - scene.ARM_BASES[arm])[:2]
        d = d / max(float(np.linalg.norm(d)), 1e-9)
        turn = 1.0 if arm == "right" else -1.0
        return np.array([-turn * d[1], turn * d[0], 0.0])

    def _face_dir(self, w: WorldView, arm: str, part: str) -> np.ndarray:
        """The horizontal normal of one of ``part``'s side faces nearest ``_pitch_dir``: the tool x
        of the grasp that lays an upright or upturned part on its side. Unsnapped, the pads close
        across a corner (34 degrees off, the 70 mm cap spans 49 mm, wider than the open pads) and
        land on its rim."""
        out = self._pitch_dir(arm, w.centre(part))
        yaw = min((w.yaw(part) + n * np.pi / 2 for n in range(4)),
                  key=lambda a: abs(_wrap(a - float(np.arctan2(out[1], out[0])))))
        return np.array([np.cos(yaw), np.sin(yaw), 0.0])

    def _stand_up(self, w: WorldView, arm: str, part: str, name: str, in_hand: bool = False) -> Goal | None:
        """Stand a part that lies on its side (or upside down) upright on the table, as a person
        would with one hand: grasp it tool down across its axis, lift it, carry it to a free spot
        (``SET_DOWN_SPOTS``), turn it about the vertical until its axis points along
        ``_pitch_dir``, pitch the tool until the part's axis is vertical, lower it until it rests,
        open, rise straight up (the open pads clear its sides) and turn the tool down again. A part
        upside down is first laid on its side the same way (turned a quarter towards
        ``_pitch_dir`` and let go) and then stood up. ``None`` when the part is upright and nothing
        is under way.

        ``in_hand``: the arm holds the part tilted, tool down near its top (the block leaning in
        the socket, grasped as it leant): it is stood up from that grasp, which turns it about the
        pads' axis as the grasp across the axis does a lying part. Put down and let go tilted, it
        fell on its side and was stood up from there, which with the grasp and the turn to undo
        took longer than a correction may.
        """
        c, tcp, rot = self.arms[arm], w.tcp_pos[arm], w.tcp_rot[arm]
        step = c.step[: -len(name) - 1] if c.step.endswith(f"_{name}") else ""
        step = step if step.startswith("stand_") else ""  # (the grasp's own steps are "approach_stand" etc.)
        width = STAND_WIDTH[part]
        centre = w.centre(part)
        axis = w.obj_rot[part][:, 2]
        lying = w.tilt(part) > LYING_TILT and w.bottom(part) < 0.01
        if step == "stand_release":
            c.stand_in_hand = False
            if w.opening[arm] < min(width + 0.012, 0.085):
                return Goal(tcp.copy(), 0.0, 0.0, 0.02, f"stand_release_{name}", rot=rot.copy())
            step = "stand_back"
        if step == "stand_back":  # the open pads clear the part's sides: rise straight up, still turned
            above = w.top(part) + 0.05
            if tcp[2] < above - 0.01:
                return Goal(np.array([tcp[0], tcp[1], above]), 0.0, 0.0, 0.1, f"stand_back_{name}", rot=rot.copy())
            step = "stand_rise"
        if step == "stand_rise":
            if tcp[2] < STAND_UP_Z - 0.02 or rot[2, 2] > -0.97:
                return Goal(np.array([tcp[0], tcp[1], max(tcp[2], STAND_UP_Z)]), _down_yaw(rot), 0.0, 0.12,
                            f"stand_rise_{name}")
            step = ""
        turning = step in ("stand_lift", "stand_carry", "stand_yaw", "stand_turn", "stand_side", "stand_lower")
        if not (lying or turning or in_hand):
            return None
        point = centre + np.array([0.0, 0.0, 0.004])
        held = (c.stand_in_hand and w.held_part(arm) == part) or w.in_gripper(arm, point, width)
        if not held:
            if turning and w.opening[arm] < OPEN_WIDTH:  # it slipped out on the way: let go, back off, start again
                return Goal(tcp.copy(), 0.0, 0.0, 0.02, f"stand_release_{name}", rot=rot.copy())
            along = axis.copy()
            along[2] = 0.0
            along = along / np.linalg.norm(along) if np.linalg.norm(along) > 0.3 else self._face_dir(w, arm, part)
            # tool x along the part's axis, towards its bottom: turned, the tool's x then points down,
            # which keeps the last joint near its home angle (the other sign turns it half a revolution)
            yaw = _nearest_equiv(float(np.arctan2(-along[1], -along[0])), w.tcp_yaw(arm), 2 * np.pi)
            yaw = w.tcp_yaw(arm) + self._wrist_turn(w, arm, yaw - w.tcp_yaw(arm))  # (a wound wrist: the long way)
            g = self._grasp_goals(w, arm, point, yaw, width, f"stand_{name}")
            if g is not None:
                return g
        out = self._pitch_dir(arm, centre)
        side = step == "stand_side" or (step not in ("stand_turn", "stand_lower") and axis[2] < -0.7)
        # laid on its side about the pads' own axis (the one that holds it), towards ``out``
        down = np.cross(rot[:, 1], np.array([0.0, 0.0, 1.0]))
        down = down / max(float(np.linalg.norm(down)), 1e-9) * (1.0 if down @ out >= 0.0 else -1.0)
        target = down if side else np.array([0.0, 0.0, 1.0])
        high = np.array([tcp[0], tcp[1], STAND_UP_Z])
        if tcp[2] < STAND_UP_Z - 0.015 and step in ("", "stand_lift"):
            return Goal(high, 0.0, 1.0, 0.1, f"stand_lift_{name}", rot=rot.copy())
        if step in ("", "stand_lift", "stand_carry"):  # to a free spot, clear of the socket and the other arm
            off = self._free_spot(w, part) - centre[:2]
            if np.linalg.norm(off) > (0.01 if step == "stand_carry" else 0.03):
                return Goal(np.array([tcp[0] + off[0], tcp[1] + off[1], STAND_UP_Z]), 0.0, 1.0, 0.15,
                            f"stand_carry_{name}", rot=rot.copy())
        if not side and step in ("", "stand_lift", "stand_carry", "stand_yaw"):
            flat = np.array([axis[0], axis[1], 0.0])
            delta = _wrap(float(np.arctan2(out[1], out[0]) - np.arctan2(flat[1], flat[0])))
            # (further off, its axis would point the tool back at the arm when it is pitched)
            if abs(delta) > (0.15 if step == "stand_yaw" else np.pi / 4):
                turn = self._wrist_turn(w, arm, delta)
                return Goal(high, 0.0, 1.0, 0.1, f"stand_yaw_{name}", rot=pin.exp3(np.array([0.0, 0.0, turn])) @ rot,
                            rot_speed=STAND_TURN_SPEED)
        cross = np.cross(axis, target)
        angle = float(np.arctan2(np.linalg.norm(cross), axis @ target))
        turn = pin.exp3(cross / max(float(np.linalg.norm(cross)), 1e-9) * angle) @ rot
        if angle > 0.08 and step != "stand_lower":
            return Goal(high, 0.0, 1.0, 0.05, f"{'stand_side' if side else 'stand_turn'}_{name}", rot=turn,
                        rot_speed=STAND_TURN_SPEED)
        # laid on its side, the part lies along the tool's axis, and the hand would reach the table
        # before the part does (lowering it there only strains the wrist): it is let go where it was
        # turned, and a part lying level falls flat, on its side
        # (with the wrist turned the arm may stall short of the table)
        lowered = step == "stand_lower" and w.bottom(part) < ON_TABLE_Z and (
            self._blocked(w, arm) or c.dwell * self.dt > STAND_LOWER_S)
        if side or w.bottom(part) < REST_GAP or lowered:
            return Goal(tcp.copy(), 0.0, 0.0, 0.02, f"stand_release_{name}", rot=rot.copy())
        return Goal(tcp - np.array([0.0, 0.0, 0.05]), 0.0, 1.0, 0.06, f"stand_lower_{name}", rot=turn)

    def _carry_and_lower(self, w: WorldView, arm: str, part: str, target_xy: np.ndarray, target_yaw: float,
                         bottom_offset: float, ready: bool, final_bottom_z: float, entry_z: float,
                         name: str) -> Goal:
        """Carry a held part over ``target_xy``, square it to ``target_yaw`` and lower it until seated."""
        tcp = w.tcp_pos[arm]
        pp = w.obj_pos[part]
        bottom = pp[2] + bottom_offset  # height of the part's lowest face
        tool_minus_bottom = tcp[2] - bottom
        yaw = self._aligned_yaw(w, arm, part, target_yaw)
        goal_xy = tcp[:2] + (target_xy - pp[:2])
        xy_err = float(np.linalg.norm(pp[:2] - target_xy))
        yaw_err = abs(_wrap(w.tcp_yaw(arm) - yaw))
        hover_z = entry_z + 0.02 + tool_minus_bottom
        if not ready:
            wait = np.array([tcp[0], tcp[1], CARRY_Z])
            if tcp[2] > CARRY_Z - 0.02:
                wait[:2] = ASSEMBLY_XY + np.array([-0.03, -0.13]) + self.hover
            return Goal(wait, yaw, 1.0, 0.25, f"wait_{name}")
        if bottom < entry_z + 0.004 and xy_err < max(LOWER_TOL_XY, 0.004):
            # Inside the cavity (or on its lead-in): keep lowering, re-centring as it goes.
            z = final_bottom_z + tool_minus_bottom - 0.004
            return Goal(np.array([goal_xy[0], goal_xy[1], z]), yaw, 1.0, 0.04, f"lower_{name}")
        if xy_err < LOWER_TOL_XY and yaw_err < LOWER_TOL_YAW and bottom < entry_z + 0.03:
            z = final_bottom_z + tool_minus_bottom - 0.004
            return Goal(np.array([goal_xy[0], goal_xy[1], z]), yaw, 1.0, 0.04, f"lower_{name}")
        if bottom < entry_z + 0.01:
            # Below the rim but not centred: back up.
            return Goal(np.array([tcp[0], tcp[1], hover_z]), yaw, 1.0, 0.08, f"backup_{name}")
        far = np.linalg.norm(tcp[:2] - goal_xy) > 0.03
        z = max(CARRY_Z, hover_z) if far else hover_z
        if far and tcp[2] < z - 0.03:
            return Goal(np.array([tcp[0], tcp[1], z]), yaw, 1.0, 0.2, f"lift_{name}")
        return Goal(np.array([goal_xy[0], goal_xy[1], z]), yaw, 1.0, 0.25 if far else 0.06, f"align_{name}")

    def _releasing(self, arm: str, part: str) -> bool:
        """The arm already opened on ``part`` (or held it seated long enough): keep releasing."""
        c = self.arms[arm]
        if c.step in (f"release_{part}", f"retract_release_{part}"):
            return True
        return c.step == f"seated_{part}" and c.dwell + 1 >= round(SEAT_DWELL_S / self.dt)

    def _hold_seated(self, w: WorldView, arm: str, part: str) -> Goal:
        """Keep a seated part pressed in place, gripper closed (the dwell before opening)."""
        return Goal(w.tcp_pos[arm].copy(), w.tcp_yaw(arm), 1.0, 0.02, f"seated_{part}")

    def _release_and_retract(self, w: WorldView, arm: str, name: str) -> Goal:
        """Open in place, then lift straight up to the carry height."""
        tcp = w.tcp_pos[arm]
        yaw = w.tcp_yaw(arm)
        if w.opening[arm] < 0.075:
            return Goal(tcp.copy(), yaw, 0.0, 0.02, name)
        return Goal(np.array([tcp[0], tcp[1], CARRY_Z]), yaw, 0.0, 0.15, f"retract_{name}")

    def _go_home(self, w: WorldView, arm: str) -> Goal:
        tcp = w.tcp_pos[arm]
        home = HOME_TCP + scene.ARM_BASES[arm]
        if w.opening[arm] < 0.075:
            return Goal(tcp.copy(), w.tcp_yaw(arm), 0.0, 0.02, "open")
        if tcp[2] < SAFE_Z - 0.01 and np.linalg.norm(tcp[:2] - home[:2]) > 0.03:
            return Goal(np.array([tcp[0], tcp[1], SAFE_Z + 0.02]), w.tcp_yaw(arm), 0.0, 0.15, "rise_home")
        return Goal(home, 0.0, 0.0, 0.3, "home")

    def _left_place(self, w: WorldView, right_clear: bool) -> Goal:
        """Carry the workpiece by the handle onto the platform, release and retract."""
        sp = w.obj_pos["blue_socket"]
        tcp = w.tcp_pos["left"]
        d = np.abs(sp[:2] - scene.PLATFORM_POS)
        on_platform = d.max() < 0.02 and sp[2] < PLATFORM_TOP + 0.004 and sp[2] > PLATFORM_TOP - 0.01
        handle = w.handle()
        holding = w.in_gripper("left", handle + np.array([0, 0, 0.006]), 2 * scene.HANDLE_HALF[0])
        if on_platform:
            if holding or (self.arms["left"].step == "release_socket" and w.opening["left"] < 0.075):
                return Goal(tcp.copy(), w.tcp_yaw("left"), 0.0, 0.02, "release_socket")
            z = tcp[2] if tcp[2] >= CARRY_Z - 0.01 else CARRY_Z
            return Goal(np.array([tcp[0], tcp[1], z]), w.tcp_yaw("left"), 0.0, 0.15, "retract_socket")
        if not holding:
            yaw = self._handle_yaw(w, w.tcp_yaw("left"))
            g = self._grasp_goals(w, "left", handle + np.array([0, 0, 0.006]), yaw, 2 * scene.HANDLE_HALF[0], "handle")
            return g if g is not None else Goal(tcp.copy(), yaw, 1.0, 0.05, "grasp_handle")
        if not right_clear:
            return Goal(tcp.copy(), w.tcp_yaw("left"), 1.0, 0.02, "hold")
        rel = tcp - sp
        s_yaw = w.yaw("blue_socket")
        rot = pin.exp3(np.array([0.0, 0.0, -s_yaw]))
        goal_xy = scene.PLATFORM_POS + (rot @ rel)[:2]
        goal_yaw = w.tcp_yaw("left") - s_yaw
        rel_z = tcp[2] - sp[2]
        err_xy = float(np.linalg.norm(sp[:2] - scene.PLATFORM_POS))
        carry_z = PLATFORM_TOP + 0.05 + rel_z
        if err_xy < 0.004:
            return Goal(np.array([goal_xy[0], goal_xy[1], PLATFORM_TOP + rel_z - 0.003]), goal_yaw, 1.0, 0.04,
                        "lower_workpiece")
        if tcp[2] < carry_z - 0.01 and err_xy > 0.01:
            return Goal(np.array([tcp[0], tcp[1], carry_z]), w.tcp_yaw("left"), 1.0, 0.08, "lift_workpiece")
        return Goal(np.array([goal_xy[0], goal_xy[1], carry_z]), goal_yaw, 1.0, 0.12 if err_xy > 0.03 else 0.05,
                    "carry_workpiece")

    # --- tracking --------------------------------------------------------------------------------
    def _track(self, w: WorldView, goals: dict[str, Goal]) -> np.ndarray:
        """Move each commanded target towards its goal (speed and acceleration limited) -> action."""
        out = []
        for arm in ARMS:
            g = goals[arm]
            c = self.arms[arm]
            if c.pos is None or np.linalg.norm(c.pos - w.tcp_pos[arm]) > 0.05:
                # resynchronised at the tool, tool down as in take_over (a stand-up pitches the tool on purpose)
                rot = w.tcp_rot[arm].copy() if c.step.startswith("stand_") else _tool_down(w.tcp_yaw(arm))
                c.pos, c.rot, c.vel = w.tcp_pos[arm].copy(), rot, np.zeros(3)
            vmax = g.speed * self.speed_scale
            err = g.pos - c.pos
            v_des = err * 4.0
            n = np.linalg.norm(v_des)
            if n > vmax:
                v_des *= vmax / n
            dv = v_des - c.vel
            dvn = np.linalg.norm(dv)
            if dvn > self.max_accel * self.dt:
                dv *= self.max_accel * self.dt / dvn
            c.vel = c.vel + dv
            step = c.vel * self.dt
            if np.linalg.norm(step) > np.linalg.norm(err):
                step = err
            c.pos = c.pos + step
            r_goal = g.rot if g.rot is not None else _tool_down(g.yaw)
            e = pin.log3(r_goal @ c.rot.T)
            en = np.linalg.norm(e)
            max_r = (g.rot_speed or self.max_rot_speed) * self.dt
            if en > max_r:
                e *= max_r / en
            c.rot = pin.exp3(e) @ c.rot
            c.grip = g.grip
            c.dwell = c.dwell + 1 if g.step == c.step else 0
            c.step = g.step
            out += [c.pos - scene.ARM_BASES[arm], mat_to_rotvec(c.rot), [c.grip]]
        return np.concatenate(out)

    @property
    def steps(self) -> dict[str, str]:
        """Current step of each arm (for display and tests)."""
        return {arm: self.arms[arm].step for arm in ARMS}


def run_episode(backend: SimBackend, seed: int, noise: float = 0.0, max_seconds: float | None = None,
                expert: ScriptedExpert | None = None, on_step=None) -> EpisodeResult:
    """Run the expert headless from ``reset(seed)`` until success, failure or the time limit."""
    obs = backend.reset(seed)
    expert = expert or ScriptedExpert(backend, noise=noise, seed=seed + 1_000_003)
    expert.reset(seed + 1_000_003)
    limit = int(round((max_seconds or backend.config.episode_seconds) * backend.control_hz))
    done_at: list[int] = []
    ts = backend.task_state()
    for t in range(limit):
        action = expert.act(obs)
        backend.act(action)
        obs = backend.observe()
        ts = backend.task_state()
        while len(done_at) < ts.progress:
            done_at.append(t + 1)
        if on_step is not None:
            on_step(t, obs, action, ts, expert)
        if ts.done:
            break
    return EpisodeResult(
        seed=seed,
        success=ts.success,
        progress=ts.progress,
        ticks=backend.ticks,
        seconds=backend.ticks / backend.control_hz,
        failure_reason=ts.failure_reason,
        subtask_ticks=tuple(done_at),
    )
