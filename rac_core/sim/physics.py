"""Named accessors over the MuJoCo model and data of the bimanual-assembly scene (dm_control's ``Physics``)."""

from __future__ import annotations

import mujoco
import numpy as np

from rac_core.sim import scene

OBJECTS = ("white_block", "blue_socket", "pink_cap")  # free task objects
PAD_OFFSET = 0.002  # pad gap at zero finger travel (m): opening = 2 x finger travel + this


def _sum2(a: float, b: float) -> float:
    """``np.sum`` of two floats, bit for bit: numpy's sum starts from 0.0, so -0.0 + -0.0 gives 0.0."""
    return 0.0 + a + b


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix of a MuJoCo (w, x, y, z) quaternion."""
    out = np.empty(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, dtype=float))
    return out.reshape(3, 3)


def mat_to_quat(mat: np.ndarray) -> np.ndarray:
    """MuJoCo (w, x, y, z) quaternion of a 3x3 rotation matrix."""
    out = np.empty(4)
    mujoco.mju_mat2Quat(out, np.asarray(mat, dtype=float).reshape(9))
    return out


def yaw_quat(yaw: float) -> np.ndarray:
    """Quaternion of a rotation by ``yaw`` (rad) about world z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def yaw_of(mat: np.ndarray) -> float:
    """Heading (rad) of a frame's x axis about world z."""
    return float(np.arctan2(mat[1, 0], mat[0, 0]))


class Physics:
    """The scene's ``MjModel`` / ``MjData`` with named, cached accessors.

    ``timestep`` is the physics step (s). Nothing here renders.
    """

    def __init__(self, timestep: float = 0.002, offscreen: tuple[int, int] = (640, 640)) -> None:
        self.xml = scene.scene_mjcf(timestep=timestep, offscreen=offscreen)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.model.opt.timestep = timestep  # exact, not the MJCF's printed digits
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.arm_qpos = {}  # arm -> qpos addresses of its 7 joints
        self.arm_dof = {}  # arm -> dof addresses of its 7 joints
        self.finger_qpos = {}  # arm -> qpos addresses of its two fingers
        self.finger_dof = {}
        self.arm_act = {}  # arm -> actuator ids of its 7 joints
        self.finger_act = {}
        self.tcp_site = {}
        self.arm_geoms = {}  # arm -> set of geom ids of that arm (links, gripper, fingers)
        self.pad_geoms = {}
        for arm in scene.ARMS:
            joints = [m.joint(f"{arm}_joint{j + 1}") for j in range(7)]
            self.arm_qpos[arm] = np.array([int(j.qposadr[0]) for j in joints])
            self.arm_dof[arm] = np.array([int(j.dofadr[0]) for j in joints])
            fingers = [m.joint(f"{arm}_finger_{s}") for s in ("a", "b")]
            self.finger_qpos[arm] = np.array([int(j.qposadr[0]) for j in fingers])
            self.finger_dof[arm] = np.array([int(j.dofadr[0]) for j in fingers])
            self.arm_act[arm] = np.array([m.actuator(f"{arm}_joint{j + 1}").id for j in range(7)])
            self.finger_act[arm] = np.array([m.actuator(f"{arm}_finger_{s}").id for s in ("a", "b")])
            self.tcp_site[arm] = m.site(f"{arm}_tcp").id
            base = m.body(f"{arm}_base").id
            self.arm_geoms[arm] = {
                g for g in range(m.ngeom) if self._is_descendant(int(m.geom_bodyid[g]), base)
            }
            self.pad_geoms[arm] = {m.geom(f"{arm}_pad_{s}").id for s in ("a", "b")}
        self.object_body = {name: m.body(name).id for name in OBJECTS}
        self.object_qpos = {name: int(m.joint(name).qposadr[0]) for name in OBJECTS}
        self.object_dof = {name: int(m.joint(name).dofadr[0]) for name in OBJECTS}
        self.object_geoms = {
            name: {g for g in range(m.ngeom) if int(m.geom_bodyid[g]) == self.object_body[name]} for name in OBJECTS
        }
        self.camera_id = {name: m.camera(name).id for name in scene.CAMERAS}
        self._tcp_sites = np.array([self.tcp_site[arm] for arm in scene.ARMS])
        self._vel = np.zeros(6)

    def _is_descendant(self, body: int, ancestor: int) -> bool:
        while body > 0:
            if body == ancestor:
                return True
            body = int(self.model.body_parentid[body])
        return False

    # --- state -------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        """Simulation time (s)."""
        return float(self.data.time)

    def reset_home(self) -> None:
        """Arms at home, grippers open, velocities zero, time zero."""
        mujoco.mj_resetData(self.model, self.data)
        for arm in scene.ARMS:
            self.data.qpos[self.arm_qpos[arm]] = scene.HOME_Q
            self.data.ctrl[self.arm_act[arm]] = scene.HOME_Q
            self.data.qpos[self.finger_qpos[arm]] = scene.FINGER_TRAVEL
            self.data.ctrl[self.finger_act[arm]] = scene.FINGER_TRAVEL
        mujoco.mj_forward(self.model, self.data)

    def set_object_pose(self, name: str, pos: np.ndarray, quat: np.ndarray) -> None:
        """Place a free object (world position, (w, x, y, z) quaternion) at rest."""
        a = self.object_qpos[name]
        self.data.qpos[a : a + 3] = pos
        self.data.qpos[a + 3 : a + 7] = np.asarray(quat) / np.linalg.norm(quat)
        d = self.object_dof[name]
        self.data.qvel[d : d + 6] = 0.0

    def forward(self) -> None:
        """Recompute derived quantities (positions, contacts) after writing qpos."""
        mujoco.mj_forward(self.model, self.data)

    def step(self, n: int = 1) -> None:
        """Advance the physics by ``n`` steps with the current controls."""
        mujoco.mj_step(self.model, self.data, n)  # n mj_step calls, looped in C

    def get_state(self) -> np.ndarray:
        """Full physics state (time, qpos, qvel, act, ctrl ...) as one vector."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        out = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, out, spec)
        return out

    def copy_data(self) -> mujoco.MjData:
        """A copy of everything the simulation holds (state, controls, warm start and the derived
        quantities as they stand), for ``restore_data``: unlike ``set_state``, which recomputes the
        derived quantities, restoring it reads back exactly what was there."""
        saved = mujoco.MjData(self.model)
        mujoco.mj_copyData(saved, self.model, self.data)
        return saved

    def restore_data(self, saved: mujoco.MjData) -> None:
        """Put back a copy from ``copy_data`` (into the same ``data`` object)."""
        mujoco.mj_copyData(self.data, self.model, saved)

    def set_state(self, state: np.ndarray) -> None:
        """Restore a vector from ``get_state`` and recompute derived quantities."""
        mujoco.mj_setState(self.model, self.data, np.asarray(state, dtype=float), mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)

    # --- arms --------------------------------------------------------------------------------
    def joint_positions(self, arm: str) -> np.ndarray:
        """The arm's 7 joint angles (rad)."""
        return self.data.qpos[self.arm_qpos[arm]].copy()

    def set_joint_targets(self, arm: str, q: np.ndarray) -> None:
        """Position-servo targets of the arm's 7 joints (rad)."""
        self.data.ctrl[self.arm_act[arm]] = q

    def joint_targets(self, arm: str) -> np.ndarray:
        """Current position-servo targets of the arm's joints (rad)."""
        return self.data.ctrl[self.arm_act[arm]].copy()

    def set_gripper(self, arm: str, closed: float) -> None:
        """Gripper command in [0, 1] (0 open, 1 closed) as finger position targets."""
        self.data.ctrl[self.finger_act[arm]] = (1.0 - closed) * scene.FINGER_TRAVEL

    def gripper_opening(self, arm: str) -> float:
        """Distance between the two pads (m)."""
        a, b = self.data.qpos[self.finger_qpos[arm]].tolist()
        return float(_sum2(a, b) + PAD_OFFSET)

    def gripper_opening_velocity(self, arm: str) -> float:
        """Rate of change of the pad distance (m/s)."""
        return _sum2(*self.data.qvel[self.finger_dof[arm]].tolist())

    def gripper_force(self, arm: str) -> float:
        """Mean finger actuator force as a fraction of its limit (0 free, about 1 squeezing hard)."""
        mean = _sum2(*self.data.actuator_force[self.finger_act[arm]].tolist()) / 2
        return -mean / scene.FINGER_FORCE

    def tcp_pose(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """Tool centre point (world position, rotation matrix)."""
        s = self.tcp_site[arm]
        return self.data.site_xpos[s].copy(), self.data.site_xmat[s].reshape(3, 3).copy()

    def tcp_pose_base(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """Tool centre point in the arm's robot base frame (which has the world's orientation)."""
        p, r = self.tcp_pose(arm)
        return p - scene.ARM_BASES[arm], r

    def tcp_velocity(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """Tool centre point (linear m/s, angular rad/s) velocity in world axes."""
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self.tcp_site[arm], self._vel, 0)
        return self._vel[3:].copy(), self._vel[:3].copy()

    def gripper_sites(self) -> np.ndarray:
        """World positions (2, 3) of the left and right tool centre points."""
        return self.data.site_xpos[self._tcp_sites]  # a copy (fancy indexing)

    # --- objects -----------------------------------------------------------------------------
    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation matrix of an object's body frame."""
        b = self.object_body[name]
        return self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy()

    def object_position(self, name: str) -> np.ndarray:
        """World position of an object's body frame (``object_pose``'s first half)."""
        return self.data.xpos[self.object_body[name]].copy()

    def object_quat(self, name: str) -> np.ndarray:
        """World (w, x, y, z) quaternion of an object."""
        return self.data.xquat[self.object_body[name]].copy()

    def object_velocity(self, name: str) -> np.ndarray:
        """World linear velocity (m/s) of an object's body origin."""
        d = self.object_dof[name]
        return self.data.qvel[d : d + 3].copy()

    # --- contacts ----------------------------------------------------------------------------
    def contact_pairs(self) -> list[tuple[int, int]]:
        """Geom id pairs of the active contacts."""
        n = self.data.ncon
        return list(zip(self.data.contact.geom1[:n].tolist(), self.data.contact.geom2[:n].tolist()))

    def touching(self, geoms_a: set[int], geoms_b: set[int]) -> bool:
        """True when any geom of ``geoms_a`` is in contact with any geom of ``geoms_b``."""
        for g1, g2 in self.contact_pairs():
            if (g1 in geoms_a and g2 in geoms_b) or (g2 in geoms_a and g1 in geoms_b):
                return True
        return False

    def arms_touching(self) -> bool:
        """True when the two arms are in contact with each other."""
        return self.touching(self.arm_geoms["left"], self.arm_geoms["right"])

    def arm_touches_object(self, arm: str, name: str) -> bool:
        """True when any geom of ``arm`` touches object ``name``."""
        return self.touching(self.arm_geoms[arm], self.object_geoms[name])

    def pads_touch_object(self, arm: str, name: str) -> tuple[bool, bool]:
        """Whether each pad (a, b) of ``arm`` touches object ``name``."""
        pa, pb = sorted(self.pad_geoms[arm])
        obj = self.object_geoms[name]
        return self.touching({pa}, obj), self.touching({pb}, obj)
