"""A stand-in for the SDK's ``XArmAPI``, driven by the simulator's MuJoCo scene (the only mock).

It mirrors the subset of ``xarm.wrapper.XArmAPI`` (xarm-python-sdk 1.18.4) that ``XArmBackend``
calls, with the SDK's signatures, units (``is_radian=True``: mm and rad) and return codes
(``0`` ok, ``1`` uncleared error, ``2`` uncleared warning, ``-1`` not connected):

* connection: ``connect``, ``disconnect``, ``connected``, ``register_connect_changed_callback``,
  ``register_error_warn_changed_callback``, ``register_state_changed_callback``;
* state: ``error_code``, ``warn_code``, ``state`` (1 moving, 2 ready, 4 stopped), ``mode``,
  ``get_err_warn_code``, ``clean_error``, ``clean_warn``, ``motion_enable``, ``set_mode``,
  ``set_state``, ``emergency_stop``;
* limits: ``set_tcp_offset``, ``set_tcp_maxacc``, ``set_collision_sensitivity``,
  ``set_reduced_mode``, ``set_reduced_max_tcp_speed``;
* motion and reports: ``set_servo_cartesian_aa`` (mode 1), ``set_servo_angle`` (mode 0, joint
  moves at ``speed``), ``get_position_aa``, ``get_servo_angle``, ``get_joint_states``;
* gripper: ``set_gripper_enable``, ``set_gripper_mode``, ``set_gripper_speed``,
  ``set_gripper_position``, ``get_gripper_position`` (pulses, 850 open .. 0 closed).

Both arms live in one ``StandInRig``: the simulator's scene (imported read-only from
``rac_core.sim``) stepped in real time by a controller thread, which turns each arm's newest servo
target into joint targets with the simulator's IK. Reports come back ``latency`` seconds old with
Gaussian ``noise``. The controller frame of each arm is the simulator's base frame (axes aligned
with the world), so a config driving the stand-in keeps ``base_rotvec = 0``.

Failures a lab sees are injected with the ``inject_*`` methods (not part of the SDK): a dropped
connection, a controller error code, the emergency stop (error 2, latched until
``release_emergency_stop``), a full command cache
(warning 11), a joint limit (error 23), and ``jitter`` (random extra delay on every call).
"""

from __future__ import annotations

import collections
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from rac_core.sim import scene
from rac_core.sim.ik import ArmIK
from rac_core.sim.physics import Physics

SDK_VERSION = "1.18.4"  # xarm-python-sdk version whose XArmAPI this stand-in mirrors
NOT_CONNECTED, OK, HAS_ERROR, HAS_WARN = -1, 0, 1, 2  # SDK return codes (xarm.x3.code.APIState)
E_EMERGENCY_STOP = 2  # controller error: emergency IO of the control box triggered
E_JOINT_LIMIT = 23  # controller error: joint angle exceeds limit
W_CACHE_FULL = 11  # controller warning: the command cache is full
GRIPPER_OPEN, GRIPPER_CLOSED = 850.0, 0.0  # xArm Gripper positions (pulses)


@dataclass(frozen=True)
class _Sample:
    t: float  # monotonic time of the sample (s)
    pos: np.ndarray  # TCP position, controller frame (m)
    rot: np.ndarray  # TCP rotation matrix, controller frame
    q: np.ndarray  # joint angles (rad)
    qd: np.ndarray  # joint velocities (rad/s)
    opening: float  # pad gap (m)


class StandInRig:
    """The simulated controllers of both arms: one MuJoCo scene, stepped in real time."""

    def __init__(
        self,
        arm_ips: dict[str, str],
        latency: float = 0.004,
        noise: float = 0.0002,
        rate_hz: float = 250.0,
    ) -> None:
        self.arm_of_ip = {ip: arm for arm, ip in arm_ips.items()}
        self.latency = latency  # age of every report (s)
        self.noise = noise  # std of report noise: metres on positions, radians on angles
        self.dt = 1.0 / rate_hz  # controller cycle (s)
        self.physics = Physics(timestep=self.dt / 2)
        self.physics.reset_home()
        self.ik = {arm: ArmIK(arm) for arm in arm_ips}
        # the physics (stepped by the controller thread); commands are single dict item stores
        # (atomic), picked up at the next cycle without waiting for one to finish
        self.lock = threading.RLock()
        self.sample_lock = threading.Lock()  # the report buffers: never held for a physics step
        self.targets: dict[str, tuple[np.ndarray, np.ndarray] | None] = {arm: None for arm in arm_ips}
        self.gripper: dict[str, float] = {arm: 0.0 for arm in arm_ips}  # 0 open .. 1 closed
        self.moving: dict[str, bool] = {arm: False for arm in arm_ips}  # the controller executes servo targets
        self.joint_goal: dict[str, tuple[np.ndarray, float] | None] = {arm: None for arm in arm_ips}  # mode 0 move: goal, rad/s
        self.held_at: dict[str, float | None] = {arm: None for arm in arm_ips}  # monotonic time of the last hold
        self.samples: dict[str, collections.deque] = {arm: collections.deque(maxlen=256) for arm in arm_ips}
        self._stop = threading.Event()
        self._record()
        self._thread = threading.Thread(target=self._run, name="xarm-stand-in", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the controller thread."""
        self._stop.set()
        self._thread.join(timeout=2.0)

    def _record(self) -> None:
        ph = self.physics
        now = time.monotonic()
        for arm in self.samples:
            p, r = ph.tcp_pose_base(arm)
            qd = ph.data.qvel[ph.arm_dof[arm]].copy()
            sample = _Sample(now, p.copy(), r.copy(), ph.joint_positions(arm).copy(), qd, ph.gripper_opening(arm))
            with self.sample_lock:
                self.samples[arm].append(sample)

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self.lock:
                for arm, target in list(self.targets.items()):
                    self._joint_move(arm)
                    if target is None or not self.moving[arm]:
                        continue
                    q, _ = self.ik[arm].solve(target[0], target[1], self.physics.joint_targets(arm), 4, 3.0 * self.dt)
                    self.physics.set_joint_targets(arm, q)
                    self.physics.set_gripper(arm, self.gripper[arm])
                self.physics.step(2)
                self._record()
            next_t += self.dt
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()  # overloaded machine: drop cycles rather than race

    def _joint_move(self, arm: str) -> None:
        """One cycle of a mode-0 joint move: the joint targets step towards the goal at its speed."""
        if self.joint_goal[arm] is None:
            return
        goal, speed = self.joint_goal[arm]
        q = self.physics.joint_targets(arm)
        step = np.clip(goal - q, -speed * self.dt, speed * self.dt)
        self.physics.set_joint_targets(arm, q + step)
        if not np.any(step):
            self.joint_goal[arm] = None

    def hold(self, arm: str) -> None:
        """The controller stops the arm where it is (state 4) and forgets its servo target."""
        self.moving[arm] = False
        self.targets[arm] = None
        self.joint_goal[arm] = None
        with self.lock:  # after a cycle that may still have used the old target
            self.physics.set_joint_targets(arm, self.physics.joint_positions(arm))
            self.held_at[arm] = time.monotonic()

    def report(self, arm: str) -> _Sample:
        """The newest sample at least ``latency`` old, with noise."""
        with self.sample_lock:
            cutoff = time.monotonic() - self.latency
            samples = self.samples[arm]
            sample = next((s for s in reversed(samples) if s.t <= cutoff), samples[0])
        n = self.noise
        rot = pin.exp3(np.random.normal(0.0, n, 3)) @ sample.rot if n else sample.rot
        return _Sample(sample.t, sample.pos + np.random.normal(0.0, n, 3) if n else sample.pos, rot,
                       sample.q + (np.random.normal(0.0, n, 7) if n else 0.0), sample.qd, sample.opening)


class StandInXArmAPI:
    """One arm's controller connection, with ``XArmAPI``'s methods (see the module docstring)."""

    def __init__(self, port: str, rig: StandInRig, is_radian: bool = True, do_not_open: bool = False) -> None:
        if not is_radian:
            raise ValueError("the stand-in mirrors XArmAPI(is_radian=True) only")
        self.port = port
        self.rig = rig
        self.arm = rig.arm_of_ip[port]
        self.jitter = 0.0  # largest random extra delay of every call (s)
        self._connected = False
        self._error = 0
        self._warn = 0
        self._state = 4  # stopped until motion is enabled and state 0 is set
        self._mode = 0
        self._enabled = False
        self._estop_pressed = False  # the emergency stop button latches until released
        self._gripper_enabled = False
        self._callbacks: dict[str, list[Callable]] = {"connect": [], "err_warn": [], "state": []}
        self.calls: list[str] = []  # names of the SDK calls made, in order (what the backend asked for)
        self.settings: dict[str, object] = {}  # the limits the backend set, by SDK call
        if not do_not_open:
            self.connect()

    # --- connection ------------------------------------------------------------------------
    def _call(self, name: str) -> bool:
        self.calls.append(name)
        if self.jitter:
            time.sleep(random.uniform(0.0, self.jitter))
        return self._connected

    def connect(self, port: str | None = None, **_: object) -> None:
        self._connected = True
        self._emit("connect", {"connected": True, "reported": True})

    def disconnect(self) -> None:
        self._connected = False

    @property
    def connected(self) -> bool:
        return self._connected

    def register_connect_changed_callback(self, callback: Callable | None = None) -> bool:
        self._callbacks["connect"].append(callback)
        return True

    def register_error_warn_changed_callback(self, callback: Callable | None = None) -> bool:
        self._callbacks["err_warn"].append(callback)
        return True

    def register_state_changed_callback(self, callback: Callable | None = None) -> bool:
        self._callbacks["state"].append(callback)
        return True

    def _emit(self, kind: str, data: dict) -> None:
        for cb in list(self._callbacks[kind]):
            cb(data)

    # --- controller state --------------------------------------------------------------------
    @property
    def error_code(self) -> int:
        return self._error

    @property
    def warn_code(self) -> int:
        return self._warn

    @property
    def state(self) -> int:
        return self._state

    @property
    def mode(self) -> int:
        return self._mode

    @property
    def has_err_warn(self) -> bool:
        return bool(self._error or self._warn)

    def get_err_warn_code(self, show: bool = False, lang: str = "en") -> tuple[int, list[int]]:
        if not self._call("get_err_warn_code"):
            return NOT_CONNECTED, [self._error, self._warn]
        return OK, [self._error, self._warn]

    def clean_error(self) -> int:
        if not self._call("clean_error"):
            return NOT_CONNECTED
        self._error = E_EMERGENCY_STOP if self._estop_pressed else 0  # a pressed button raises it again
        self._emit("err_warn", {"error_code": 0, "warn_code": self._warn})
        return OK

    def clean_warn(self) -> int:
        if not self._call("clean_warn"):
            return NOT_CONNECTED
        self._warn = 0
        return OK

    def motion_enable(self, enable: bool = True, servo_id: int | None = None) -> int:
        if not self._call("motion_enable"):
            return NOT_CONNECTED
        if self._error:
            return HAS_ERROR
        self._enabled = bool(enable)
        return OK

    def set_mode(self, mode: int = 0, detection_param: int = 0) -> int:
        if not self._call("set_mode"):
            return NOT_CONNECTED
        if mode != self._mode:
            self.rig.hold(self.arm)  # a new mode starts from no target
        self._mode = mode
        return OK

    def set_state(self, state: int = 0) -> int:
        if not self._call("set_state"):
            return NOT_CONNECTED
        if state == 4:
            self._set_state(4)
            self.rig.hold(self.arm)
            return OK
        if self._error:
            return HAS_ERROR
        if state == 0 and self._enabled:
            self._set_state(2)  # ready; 1 once servo targets arrive
        return OK

    def _set_state(self, state: int) -> None:
        if state != self._state:
            self._state = state
            self._emit("state", {"state": state})

    def emergency_stop(self) -> None:
        self._call("emergency_stop")
        self._fault(error=E_EMERGENCY_STOP)

    # --- limits -------------------------------------------------------------------------------
    def _setting(self, name: str, value: object) -> int:
        if not self._call(name):
            return NOT_CONNECTED
        self.settings[name] = value
        return OK

    def set_tcp_offset(self, offset, is_radian: bool | None = None, wait: bool = True, **_: object) -> int:
        return self._setting("set_tcp_offset", list(offset))

    def set_tcp_maxacc(self, acc: float) -> int:
        return self._setting("set_tcp_maxacc", acc)

    def set_collision_sensitivity(self, value: int, wait: bool = True) -> int:
        return self._setting("set_collision_sensitivity", value)

    def set_reduced_mode(self, on: bool) -> int:
        return self._setting("set_reduced_mode", on)

    def set_reduced_max_tcp_speed(self, speed: float) -> int:
        return self._setting("set_reduced_max_tcp_speed", speed)

    # --- motion and reports -------------------------------------------------------------------
    def set_servo_cartesian_aa(self, axis_angle_pose, speed=None, mvacc=None, is_radian=None, is_tool_coord=False,
                               relative=False, **_: object) -> int:
        if not self._call("set_servo_cartesian_aa"):
            return NOT_CONNECTED
        if self._error:
            return HAS_ERROR
        if self._warn:
            return HAS_WARN
        if not self._enabled or self._mode != 1 or self._state not in (1, 2):
            return 9  # state not ready to move (SDK APIState.STATE_NOT_READY)
        pose = np.asarray(axis_angle_pose, dtype=float)
        self.rig.targets[self.arm] = (pose[:3] / 1000.0, pin.exp3(pose[3:6]))
        self.rig.moving[self.arm] = True
        self._set_state(1)
        return OK

    def set_servo_angle(self, servo_id=None, angle=None, speed=None, mvacc=None, mvtime=None, relative=False,
                        is_radian=None, wait=False, timeout=None, **_: object) -> int:
        if not self._call("set_servo_angle"):
            return NOT_CONNECTED
        if self._error:
            return HAS_ERROR
        if not self._enabled or self._mode != 0 or self._state not in (1, 2):
            return 9  # state not ready to move
        goal = np.asarray(angle, dtype=float)[:7]
        self.rig.joint_goal[self.arm] = (goal, float(speed or 0.35))
        self._set_state(1)
        if wait:
            deadline = time.monotonic() + (timeout or 60.0)
            while self.rig.joint_goal[self.arm] is not None and time.monotonic() < deadline:
                time.sleep(0.01)
        return OK

    def get_position_aa(self, is_radian: bool | None = None) -> tuple[int, list[float]]:
        if not self._call("get_position_aa"):
            return NOT_CONNECTED, [0.0] * 6
        s = self.rig.report(self.arm)
        return OK, [*(s.pos * 1000.0).tolist(), *pin.log3(s.rot).tolist()]

    def get_servo_angle(self, servo_id=None, is_radian=None, is_real=False) -> tuple[int, list[float]]:
        if not self._call("get_servo_angle"):
            return NOT_CONNECTED, [0.0] * 7
        return OK, self.rig.report(self.arm).q.tolist()

    def get_joint_states(self, is_radian=None, num=3) -> tuple[int, list[list[float]]]:
        if not self._call("get_joint_states"):
            return NOT_CONNECTED, [[0.0] * 7] * 3
        s = self.rig.report(self.arm)
        return OK, [s.q.tolist(), s.qd.tolist(), [0.0] * 7]

    # --- gripper ------------------------------------------------------------------------------
    def set_gripper_enable(self, enable: bool, **_: object) -> int:
        if not self._call("set_gripper_enable"):
            return NOT_CONNECTED
        self._gripper_enabled = bool(enable)
        return OK

    def set_gripper_mode(self, mode: int, **_: object) -> int:
        return self._setting("set_gripper_mode", mode)

    def set_gripper_speed(self, speed: float, **_: object) -> int:
        return self._setting("set_gripper_speed", speed)

    def set_gripper_position(self, pos, wait=False, speed=None, auto_enable=False, timeout=None, **_: object) -> int:
        if not self._call("set_gripper_position"):
            return NOT_CONNECTED
        if self._error:
            return HAS_ERROR
        closed = (GRIPPER_OPEN - float(pos)) / (GRIPPER_OPEN - GRIPPER_CLOSED)
        self.rig.gripper[self.arm] = min(max(closed, 0.0), 1.0)
        return OK

    def get_gripper_position(self, **_: object) -> tuple[int, float]:
        if not self._call("get_gripper_position"):
            return NOT_CONNECTED, 0.0
        opening = self.rig.report(self.arm).opening
        full = 2 * scene.FINGER_TRAVEL
        return OK, GRIPPER_CLOSED + (GRIPPER_OPEN - GRIPPER_CLOSED) * min(max(opening / full, 0.0), 1.0)

    # --- injected failures (not SDK calls) ----------------------------------------------------
    def _fault(self, error: int = 0, warn: int = 0) -> None:
        self._error = error or self._error
        self._warn = warn or self._warn
        if error:
            self._enabled = False
            self._set_state(4)
            self.rig.hold(self.arm)
        self._emit("err_warn", {"error_code": self._error, "warn_code": self._warn})

    def inject_connection_drop(self, notify: bool = True) -> None:
        """The network cable is pulled: every call returns -1; the controller holds the arm.

        ``notify=False``: the SDK's report thread does not notice (no callback); only the next
        call finds the connection gone.
        """
        self._connected = False
        self.rig.hold(self.arm)
        if notify:
            self._emit("connect", {"connected": False, "reported": False})

    def inject_error(self, code: int) -> None:
        """The controller raises error ``code`` and stops (state 4)."""
        self._fault(error=code)

    def inject_emergency_stop(self) -> None:
        """The emergency stop button is pressed (error 2, state 4); it stays pressed until released."""
        self._estop_pressed = True
        self._fault(error=E_EMERGENCY_STOP)

    def release_emergency_stop(self) -> None:
        """The operator twists the emergency stop button out; error 2 can be cleared again."""
        self._estop_pressed = False

    def inject_cache_full(self) -> None:
        """The command cache overflows (warning 11); servo commands return 2 until cleared."""
        self._fault(warn=W_CACHE_FULL)

    def inject_joint_limit(self) -> None:
        """A joint reaches its limit (error 23, state 4)."""
        self._fault(error=E_JOINT_LIMIT)


def stand_in_factory(arm_ips: dict[str, str], **rig_options: float) -> tuple[StandInRig, Callable[[str], StandInXArmAPI]]:
    """A rig for both arms and the ``api_factory`` that ``XArmBackend`` calls with each arm's IP."""
    rig = StandInRig(arm_ips, **rig_options)
    return rig, lambda ip: StandInXArmAPI(ip, rig, is_radian=True)
