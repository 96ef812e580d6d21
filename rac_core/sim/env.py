"""``SimBackend``: the MuJoCo bimanual-assembly simulator behind the ``Backend`` interface.

Per ``act`` call (one control period, 1 / ``control_hz`` s): validate and clip the 14-D action,
turn each arm's end-effector target into joint targets with Pinocchio differential IK (damped,
joint-limited, joint-speed-limited), set the gripper finger targets, run the physics substeps,
and update the task's detectors. Nothing renders unless cameras are enabled; then the render
process receives joint snapshots and ``observe()`` returns its newest frames with their times.

Orientation convention (action and state): the rotation vector ``r`` of an arm gives the tool
orientation ``R = exp(r) @ R_DOWN`` in the arm's base frame, where ``R_DOWN`` is the tool
pointing straight down with its fingers closing along the world y axis. ``r = (0, 0, yaw)``
turns the tool about the vertical; the home pose has ``r = 0``. This keeps the usual,
tool-down working orientations far from the rotation-vector singularity at pi.

State (39-D, ``STATE_NAMES``), per arm: tool position (base frame, m), rotation vector (as above),
linear (m/s) and angular (rad/s) velocity in world axes, pad opening (m), its rate (m/s), finger
force as a fraction of its limit, last gripper command; then the right tool's position relative
to the left one (world axes, m), their relative rotation vector (left tool frame) and their
distance (m). Privileged (60-D, ``PRIVILEGED_NAMES``): per object world position, (w, x, y, z)
quaternion and linear velocity, then the platform's top-centre position; then the same
positions as differences (world axes, m) that the task turns on: each object from each tool
(``{obj}.from_{arm}_tool``), the block from the socket, the cap from the block and the socket
from the platform top (``RELATIVE_PAIRS``). The differences repeat what the absolute positions
already say, but a small network reads a millimetre-scale offset from one feature far more
precisely than from two features normalised over the whole workspace (robosuite's low-dimensional
observations carry ``object_to_eef`` differences for the same reason).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import pinocchio as pin

from rac_core.backend import (
    ACTION_DIM,
    ARMS,
    ActionSpec,
    AppliedAction,
    Backend,
    CameraIntrinsics,
    NotConnected,
    Observation,
    ObservationSpec,
    TaskState,
    UnknownCamera,
    validate_action,
)
from rac_core.errors import InvalidInput
from rac_core.se3 import vector_norm
from rac_core.sim import scene
from rac_core.sim.ik import ArmIK
from rac_core.sim.physics import OBJECTS, Physics
from rac_core.sim.task import PLATFORM_TOP, BimanualAssemblyTask, Randomization
from rac_core.station import EPISODE_LIMIT_S

R_DOWN = np.diag([1.0, -1.0, -1.0])  # tool pointing down: its z axis is world -z
SHOULDER_HEIGHT = scene.XARM7_MDH[0][2]  # height of joint 2's axis above the base (m)
_SHOULDER = np.array([0.0, 0.0, SHOULDER_HEIGHT])  # joint 2's axis in the base frame (m)


def rotvec_to_mat(r: np.ndarray) -> np.ndarray:
    """Tool rotation matrix (base frame) of an action/state rotation vector."""
    return pin.exp3(np.asarray(r, dtype=float)) @ R_DOWN


def mat_to_rotvec(rot: np.ndarray) -> np.ndarray:
    """Action/state rotation vector of a tool rotation matrix (base frame)."""
    return pin.log3(rot @ R_DOWN.T)


@dataclass(frozen=True)
class Workspace:
    """Reachable box and sphere for tool-centre-point targets, in each arm's base frame."""

    low: tuple[float, float, float] = (0.05, -0.75, 0.005)  # box lower corner (m)
    high: tuple[float, float, float] = (0.75, 0.75, 0.60)  # box upper corner (m)
    reach: float = scene.ARM_REACH  # largest distance from the shoulder (joint 2 axis) (m)

    @cached_property
    def _box(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.low), np.array(self.high)

    def clip(self, p: np.ndarray) -> tuple[np.ndarray, bool]:
        """``p`` moved into the workspace, and whether it had to be moved."""
        low, high = self._box
        q = p.clip(low, high)  # = np.clip(p, low, high), without its dispatch
        d = q - _SHOULDER
        n = vector_norm(d)
        if n > self.reach:
            q = (_SHOULDER + d * (self.reach / n)).clip(low, high)
        return q, max(map(abs, (q - p).tolist())) > 1e-12


@dataclass(frozen=True)
class SimConfig:
    """Settings of the simulator backend."""

    control_hz: float = 60.0  # control rate (Hz)
    physics_dt: float = 0.002  # largest physics step (s); the step is 1 / (control_hz * substeps)
    cameras: tuple[str, ...] = ()  # cameras to render, subset of scene.CAMERAS; () = no rendering
    image_size: tuple[int, int] = (224, 224)  # camera image (height, width) (pixels)
    sync_images: bool = False  # observe() waits for frames of the current state (slower, exact)
    ik_iters: int = 8  # IK iterations per control period
    max_joint_speed: float = 3.0  # joint speed limit of the IK output (rad/s)
    episode_seconds: float = EPISODE_LIMIT_S  # time limit of an episode (s), reported by ``time_up``
    workspace: Workspace = field(default_factory=Workspace)  # where targets are clipped to
    randomization: Randomization = field(default_factory=Randomization)  # initial object poses


def _state_names() -> tuple[str, ...]:
    names = []
    for arm in ARMS:
        for part in ("ee_pos", "ee_rotvec", "ee_linvel", "ee_angvel"):
            names += [f"{arm}.{part}.{a}" for a in "xyz"]
        names += [f"{arm}.gripper_opening", f"{arm}.gripper_opening_vel", f"{arm}.gripper_force", f"{arm}.gripper_cmd"]
    names += [f"rel.pos.{a}" for a in "xyz"] + [f"rel.rotvec.{a}" for a in "xyz"] + ["rel.distance"]
    return tuple(names)


RELATIVE_PAIRS = (("white_block", "blue_socket"), ("pink_cap", "white_block"), ("blue_socket", "platform"))
"""(object, reference) position differences of the privileged state, besides object from tool."""


def _privileged_names() -> tuple[str, ...]:
    names = []
    for obj in OBJECTS:
        names += [f"{obj}.pos.{a}" for a in "xyz"] + [f"{obj}.quat.{a}" for a in "wxyz"]
        names += [f"{obj}.linvel.{a}" for a in "xyz"]
    names += ["platform.pos.x", "platform.pos.y", "platform.pos.z"]
    for obj in OBJECTS:
        for arm in ARMS:
            names += [f"{obj}.from_{arm}_tool.{a}" for a in "xyz"]
    for obj, ref in RELATIVE_PAIRS:
        names += [f"{obj}.from_{ref}.{a}" for a in "xyz"]
    return tuple(names)


STATE_NAMES = _state_names()
_ARM_STATE = sum(n.startswith(f"{ARMS[0]}.") for n in STATE_NAMES)  # entries per arm (16); 7 relative ones follow
PRIVILEGED_NAMES = _privileged_names()
PLATFORM_TOP_CENTRE = np.array([scene.PLATFORM_POS[0], scene.PLATFORM_POS[1], PLATFORM_TOP])  # world (m)


class SimBackend(Backend):
    """The bimanual-assembly task in MuJoCo, driven by 14-D end-effector targets."""

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = c = config or SimConfig()
        for cam in c.cameras:
            if cam not in scene.CAMERAS:
                raise UnknownCamera(cam, scene.CAMERAS)
        if c.control_hz <= 0 or c.physics_dt <= 0:
            raise InvalidInput("control_hz and physics_dt must be positive")
        self.substeps = max(1, int(np.ceil(1.0 / (c.control_hz * c.physics_dt) - 1e-9)))
        h, w = c.image_size
        self.physics = Physics(timestep=1.0 / (c.control_hz * self.substeps), offscreen=(max(w, 640), max(h, 640)))
        self.task = BimanualAssemblyTask(c.randomization)
        self.ik = {arm: ArmIK(arm) for arm in ARMS}
        self._renderer = None
        self._connected = False
        self._gripper_cmd = {arm: 0.0 for arm in ARMS}
        self._target = np.zeros(ACTION_DIM)
        self._ticks = 0
        self._images: dict[str, np.ndarray] = {}
        self._image_times: dict[str, float] = {}
        lo = np.array(c.workspace.low)
        hi = np.array(c.workspace.high)
        arm_low = np.concatenate([lo, [-np.pi] * 3, [0.0]])
        arm_high = np.concatenate([hi, [np.pi] * 3, [1.0]])
        self._action_spec = ActionSpec(
            shape=(ACTION_DIM,),
            low=np.tile(arm_low, 2).astype(np.float32),
            high=np.tile(arm_high, 2).astype(np.float32),
            names=tuple(f"{arm}.{n}" for arm in ARMS for n in ("x", "y", "z", "rx", "ry", "rz", "gripper")),
        )
        self._obs_spec = ObservationSpec(
            state_names=STATE_NAMES,
            privileged_names=PRIVILEGED_NAMES,
            cameras={cam: (h, w, 3) for cam in c.cameras},
        )
        self.physics.reset_home()
        self.task.initialize_episode(self.physics, np.random.default_rng(0))

    # --- lifecycle ---------------------------------------------------------------------------
    def connect(self) -> None:
        """Start the render process when cameras are enabled."""
        if self._connected:
            return
        if self.config.cameras:
            from rac_core.sim.renderer import RenderProcess

            h, w = self.config.image_size
            self._renderer = RenderProcess(self.physics.xml, self.config.cameras, h, w, self.physics.model.nq)
            self._renderer.start()
        self._connected = True

    def close(self) -> None:
        """Stop the render process."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._connected = False

    @property
    def is_connected(self) -> bool:
        """True between ``connect()`` and ``close()``."""
        return self._connected

    def __enter__(self) -> SimBackend:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _require(self) -> None:
        if not self._connected:
            raise NotConnected("SimBackend is not connected: call connect() first")

    # --- specs -------------------------------------------------------------------------------
    @property
    def observation_spec(self) -> ObservationSpec:
        """Names of the 39 state and 60 privileged entries, and the camera image shapes."""
        return self._obs_spec

    @property
    def action_spec(self) -> ActionSpec:
        """14-D action: per arm [x, y, z, rx, ry, rz, gripper] in the arm's base frame."""
        return self._action_spec

    @property
    def camera_names(self) -> tuple[str, ...]:
        """The enabled cameras."""
        return self.config.cameras

    @property
    def control_hz(self) -> float:
        """Control rate (Hz)."""
        return self.config.control_hz

    def _check_camera(self, name: str) -> int:
        if name not in scene.CAMERAS:
            raise UnknownCamera(name, scene.CAMERAS)
        return self.physics.camera_id[name]

    def camera_intrinsics(self, name: str) -> CameraIntrinsics:
        """Pinhole intrinsics at the configured image size (integer coordinates are pixel centres)."""
        cid = self._check_camera(name)
        h, w = self.config.image_size
        fy = (h / 2.0) / np.tan(np.radians(self.physics.model.cam_fovy[cid]) / 2.0)
        return CameraIntrinsics(width=w, height=h, fx=fy, fy=fy, cx=w / 2.0 - 0.5, cy=h / 2.0 - 0.5)

    def camera_extrinsics(self, name: str) -> np.ndarray:
        """4x4 world -> camera transform (OpenCV axes: x right, y down, z forward) at the current state."""
        cid = self._check_camera(name)
        pos = self.physics.data.cam_xpos[cid]
        rot = self.physics.data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        t = np.eye(4)
        t[:3, :3] = rot.T
        t[:3, 3] = -rot.T @ pos
        return t

    def project(self, points_world: np.ndarray, camera: str) -> np.ndarray:
        """Pixel coordinates (N, 2) of world points (N, 3) in ``camera`` at the current state."""
        k = self.camera_intrinsics(camera).matrix
        t = self.camera_extrinsics(camera)
        p = np.asarray(points_world, dtype=float).reshape(-1, 3)
        pc = p @ t[:3, :3].T + t[:3, 3]
        uv = pc @ k.T
        return uv[:, :2] / uv[:, 2:3]

    def gripper_sites(self) -> np.ndarray:
        """World positions (2, 3) of the left and right tool centre points."""
        return self.physics.gripper_sites()

    # --- episode -----------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> Observation:
        """New episode: arms home, objects drawn from ``seed``; waits for its first frames."""
        self._require()
        rng = np.random.default_rng(seed)
        self.task.initialize_episode(self.physics, rng)
        self._gripper_cmd = {arm: 0.0 for arm in ARMS}
        self._ticks = 0
        self._target = self.current_action()
        self._images, self._image_times = {}, {}
        if self._renderer is not None:
            seq = self._renderer.submit(self.physics.data.qpos, self.physics.time)
            self._take_frames(*self._renderer.wait_for(seq))
        return self.observe()

    def _take_frames(self, images: dict[str, np.ndarray], t_sim: float, seq: int) -> None:
        if seq >= 0:
            self._images = images
            self._image_times = {cam: t_sim for cam in images}

    def observe(self, images: bool = True) -> Observation:
        """State, privileged state and the newest camera frames (each with the sim time it shows).

        ``images=False`` skips the render request (the frames returned are the previous ones).
        """
        self._require()
        if self._renderer is not None and images:
            seq = self._renderer.submit(self.physics.data.qpos, self.physics.time)
            if self.config.sync_images:
                self._take_frames(*self._renderer.wait_for(seq))
            else:
                self._take_frames(*self._renderer.latest())
        return Observation(
            state=self.state_vector(),
            privileged=self.privileged_vector(),
            t_sim=self.physics.time,
            images=dict(self._images),
            image_times=dict(self._image_times),
        )

    def state_vector(self) -> np.ndarray:
        """The 39-D proprioceptive state (``STATE_NAMES``), float32."""
        ph = self.physics
        out = np.empty(len(STATE_NAMES))  # float64, filled in place (the values a concatenation would give)
        poses = {arm: ph.tcp_pose(arm) for arm in ARMS}
        for k, arm in enumerate(ARMS):
            p, r = poses[arm]
            v, w = ph.tcp_velocity(arm)
            s = _ARM_STATE * k
            out[s : s + 3] = p - scene.ARM_BASES[arm]  # = ph.tcp_pose_base(arm)
            out[s + 3 : s + 6] = mat_to_rotvec(r)
            out[s + 6 : s + 9] = v
            out[s + 9 : s + 12] = w
            out[s + 12 : s + 16] = (ph.gripper_opening(arm), ph.gripper_opening_velocity(arm), ph.gripper_force(arm),
                                    self._gripper_cmd[arm])
        (pl, rl), (pr, rr) = poses["left"], poses["right"]
        rel = pr - pl
        s = _ARM_STATE * len(ARMS)
        out[s : s + 3] = rel
        out[s + 3 : s + 6] = pin.log3(rl.T @ rr)
        out[s + 6] = vector_norm(rel)
        return out.astype(np.float32)

    def privileged_vector(self) -> np.ndarray:
        """The 60-D privileged state (``PRIVILEGED_NAMES``): object poses, velocities and the
        position differences the task turns on, float32."""
        ph = self.physics
        out = np.empty(len(PRIVILEGED_NAMES))  # float64, filled in place in PRIVILEGED_NAMES order
        where = {obj: ph.object_position(obj) for obj in OBJECTS}
        where["platform"] = PLATFORM_TOP_CENTRE
        for k, obj in enumerate(OBJECTS):
            s = 10 * k
            out[s : s + 3] = where[obj]
            out[s + 3 : s + 7] = ph.object_quat(obj)
            out[s + 7 : s + 10] = ph.object_velocity(obj)
        s = 10 * len(OBJECTS)
        out[s : s + 3] = PLATFORM_TOP_CENTRE
        s += 3
        tools = ph.gripper_sites()  # world positions, in ARMS order
        for obj in OBJECTS:
            out[s : s + 3 * len(ARMS)] = (where[obj] - tools).ravel()
            s += 3 * len(ARMS)
        for obj, ref in RELATIVE_PAIRS:
            out[s : s + 3] = where[obj] - where[ref]
            s += 3
        return out.astype(np.float32)

    def current_action(self) -> np.ndarray:
        """The action that holds the current tool poses and gripper commands (14-D, float64)."""
        out = []
        for arm in ARMS:
            p, r = self.physics.tcp_pose_base(arm)
            out += [p, mat_to_rotvec(r), [self._gripper_cmd[arm]]]
        return np.concatenate(out)

    def clip_action(self, action: np.ndarray) -> AppliedAction:
        """Validate and clip an action without applying it."""
        a = validate_action(action)
        out = a.copy()
        pos_clipped, grip_clipped = [], []
        for i, _arm in enumerate(ARMS):
            s = 7 * i
            out[s : s + 3], pc = self.config.workspace.clip(a[s : s + 3])
            requested = float(a[s + 6])
            g = min(max(requested, 0.0), 1.0)  # = np.clip, signed zeros included
            grip_clipped.append(g != requested)
            out[s + 6] = g
            pos_clipped.append(pc)
        return AppliedAction(
            action=out.astype(np.float32),
            position_clipped=tuple(pos_clipped),
            gripper_clipped=tuple(grip_clipped),
            requested=a.astype(np.float32),
        )

    def act(self, action: np.ndarray) -> AppliedAction:
        """Apply one control period of a 14-D end-effector action; returns it after clipping."""
        self._require()
        applied = self.clip_action(action)
        a = applied.action.astype(np.float64)
        c = self.config
        step = c.max_joint_speed / c.control_hz
        for i, arm in enumerate(ARMS):
            s = 7 * i
            rot = rotvec_to_mat(a[s + 3 : s + 6])
            q, _ = self.ik[arm].solve(a[s : s + 3], rot, self.physics.joint_targets(arm), c.ik_iters, step)
            self.physics.set_joint_targets(arm, q)
            self.physics.set_gripper(arm, a[s + 6])
            self._gripper_cmd[arm] = float(a[s + 6])
        self._target = a
        self.physics.step(self.substeps)
        self.task.update(self.physics, self.substeps * self.physics.model.opt.timestep)
        self._ticks += 1
        return applied

    def task_state(self) -> TaskState:
        """Current sub-task, progress, success and irrecoverable failure."""
        return self.task.state()

    @property
    def ticks(self) -> int:
        """Control periods since the last reset."""
        return self._ticks

    @property
    def time_up(self) -> bool:
        """The episode has run for ``episode_seconds``."""
        return self._ticks >= int(round(self.config.episode_seconds * self.config.control_hz))

    @contextmanager
    def fork(self) -> Iterator[SimBackend]:
        """Run ahead and come back: on leaving the block the simulation is as it was on entering.

        Inside, ``act`` and ``observe`` go on from the current state as usual; afterwards the
        physics, the task's bookkeeping (progress, failure, the arms' lock timer), the tick count
        and the held command are restored, so the episode continues as if nothing had run. The
        dagger oracle drives its own segments this way from the states a policy reaches. Observe
        with ``images=False`` inside: a render process keeps no forked frames apart.
        """
        t = self.task
        data = self.physics.copy_data()
        saved = (t.progress, t.failure, t.lock_time, self._ticks, dict(self._gripper_cmd), self._target.copy())
        try:
            yield self
        finally:
            self.physics.restore_data(data)
            t.progress, t.failure, t.lock_time, self._ticks, self._gripper_cmd, self._target = saved

    def get_state(self) -> np.ndarray:
        """Snapshot of the full simulation (physics and task bookkeeping) for ``set_state``."""
        extra = [self.task.progress, self.task.lock_time, self._ticks, self._gripper_cmd["left"], self._gripper_cmd["right"]]
        return np.concatenate([self.physics.get_state(), extra])

    def set_state(self, state: np.ndarray) -> None:
        """Restore a snapshot from ``get_state`` (the failure flag is recomputed)."""
        state = np.asarray(state, dtype=float)
        self.physics.set_state(state[:-5])
        progress, lock_time, ticks, gl, gr = state[-5:]
        self.task.progress, self.task.lock_time, self.task.failure = int(progress), float(lock_time), None
        self._ticks = int(ticks)
        self._gripper_cmd = {"left": float(gl), "right": float(gr)}
