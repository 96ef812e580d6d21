"""``XArmBackend``: two UFACTORY xArm 7 arms behind the ``Backend`` interface (xarm-python-sdk).

One SDK connection (``XArmAPI``) per arm, in servo (streaming) Cartesian mode: every ``act`` sends
each arm's tool target with ``set_servo_cartesian_aa`` once. The 14-D action means what it means
in the simulator: per arm, the tool centre point position (m) and rotation vector ``r`` with the
tool orientation ``exp(r) @ R_DOWN``, both in the arm's *action frame* (origin at the arm's base,
axes of the world, as the simulator's base frames are), then the gripper in ``[0, 1]``. The robot
config gives each base's pose in the world; the controller's own frame is the base rotated by
``base_rotvec``, so ``p_ctrl = R_base^T p`` and ``R_ctrl = R_base^T R``.

Safety, in the order the controller expects it:

* ``connect`` sets the TCP offset, the collision sensitivity, the TCP acceleration limit and the
  reduced-mode TCP speed limit from the config; it neither clears errors nor enables motion.
* Nothing moves until ``resume()`` (the operator's button): it clears errors and warnings, enables
  motion, enters servo mode (``set_mode(1)``, ``set_state(0)``) and starts from where the tools are.
* Every action passes a ``SafetyFilter`` built from the config's workspace and speed limits.
* A controller error or warning code, the emergency stop, state 4, an SDK call that fails, a
  lost connection or a servo command slower than ``max_command_latency`` on either arm *holds*
  both arms at once (``set_state(4)`` on every connected arm, from the SDK's callback thread when
  the SDK reports it, else at the next ``act``) and nothing more is sent until ``resume()``
  succeeds. ``act`` then returns the pose the arms hold instead of raising, ``observe`` the last
  full report, and ``hold_reason()`` / ``task_state()`` carry the arm, the SDK's code and message
  (``right arm: emergency_stop 2: ...``), so the station ends the episode at its next tick, files
  the reason with it and shows it to the operator.

Cameras (the config's ``cameras``) capture in their own threads (``rac_core.robot.camera``);
``observe`` puts each one's newest frame into ``Observation.images`` without waiting, with the
time it was captured in ``image_times`` (the observation clock, as ``t_sim``).

``move_home`` is ``rac robot home``: both arms to the config's ``home_joints`` in position mode.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from rac_core.backend import (
    ACTION_DIM,
    ARM_ACTION_DIM,
    ARMS,
    CAMERA_NAMES,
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
from rac_core.errors import Conflict
from rac_core.robot.camera import Camera, open_camera
from rac_core.robot.config import Camera as CameraConfig
from rac_core.robot.config import RobotConfig
from rac_core.safety import SafetyConfig, SafetyFilter
from rac_core.sim.env import R_DOWN, STATE_NAMES
from rac_core.sim.task import SUBTASKS
from rac_core.vocabulary import Actor

_ARM_STATE = sum(n.startswith(f"{ARMS[0]}.") for n in STATE_NAMES)  # state entries per arm
HOME_TOLERANCE = 0.01  # largest joint error that counts as arrived home (rad)
GRIPPER_DEADBAND = 0.02  # a gripper command closer than this to the last one sent is not resent (0..1 units)

# Messages for the codes the backend meets most; the SDK's own tables are used when installed.
_ERRORS = {2: "Emergency IO of the control box triggered (emergency stop)", 22: "Self-collision error",
           23: "Joint angle exceeds limit", 24: "Speed exceeds limit", 31: "Collision caused abnormal current"}
_WARNINGS = {11: "Controller command cache is full", 12: "User instruction parameter error"}
_API = {-1: "not connected", 1: "uncleared controller error", 2: "uncleared controller warning",
        3: "response timeout", 9: "state not ready to move"}


@dataclass(frozen=True)
class ArmStatus:
    """What one controller reports, read without moving anything (``rac robot check``)."""

    arm: str  # "left" or "right"
    ip: str  # controller address
    connected: bool  # the SDK connection is up
    state: int  # controller state: 1 moving, 2 ready, 3 paused, 4 stopped
    mode: int  # controller mode: 0 position, 1 servo
    error_code: int  # controller error code (0 none)
    warn_code: int  # controller warning code (0 none)
    message: str  # the SDK's text for the error or warning; "" when none
    joints: tuple[float, ...]  # joint angles (rad)
    tool_position: tuple[float, float, float]  # TCP position, action frame (m)
    tool_rotvec: tuple[float, float, float]  # TCP rotation vector about R_DOWN, action frame (rad)
    gripper_opening: float  # pad gap (m)


class RobotHeld(Conflict):
    """The arms are held (start-up or after a fault); nothing moves until ``resume()``."""


class ControllerFault(RobotHeld):
    """A controller or connection fault on one arm; both arms are held until ``resume()``.

    ``kind`` is ``error`` or ``warning`` (controller codes), ``emergency_stop``, ``stopped``
    (state 4), ``connection`` (lost), ``api`` (an SDK call returned a non-zero code) or
    ``latency`` (a servo command took longer than the config's ``max_command_latency``; code 0).
    """

    def __init__(self, arm: str, kind: str, code: int, message: str) -> None:
        what = f"{kind} {code}" if code else kind
        super().__init__(f"{arm} arm: {what}: {message}", arm=arm, kind=kind, code=code)
        self.arm, self.kind, self.code, self.sdk_message = arm, kind, code, message


def _sdk_import() -> contextlib.AbstractContextManager:
    """The SDK prints its version to stdout on import; send it to stderr (``--json`` stays clean)."""
    return contextlib.redirect_stdout(sys.stderr)


def controller_message(kind: str, code: int) -> str:
    """The SDK's text for a controller error/warning code (its tables when installed)."""
    try:
        with _sdk_import():
            from xarm.core.config.x_code import ControllerErrorCodeMap, ControllerWarnCodeMap

        table = ControllerErrorCodeMap if kind in ("error", "emergency_stop") else ControllerWarnCodeMap
        entry = table.get(code, {}).get("en", {})
        if entry.get("title"):
            return entry["title"]
    except ImportError:
        pass
    if kind == "api":
        return _API.get(code, "SDK call failed")
    return (_ERRORS if kind in ("error", "emergency_stop") else _WARNINGS).get(code, f"controller {kind} code")


def sdk_api_factory(ip: str) -> Any:
    """A real ``XArmAPI`` connection to the controller at ``ip`` (needs ``xarm-python-sdk``)."""
    with _sdk_import():
        from xarm.wrapper import XArmAPI

    return XArmAPI(ip, is_radian=True)


class XArmBackend(Backend):
    """Two xArm 7 controllers driven in servo Cartesian mode at ``config.control_hz``."""

    operator_resume = True  # nothing moves after connect() or a fault until resume()

    def __init__(
        self,
        config: RobotConfig,
        api_factory: Callable[[str], Any] = sdk_api_factory,
        *,
        camera_factory: Callable[[str, CameraConfig], Camera] = open_camera,
        on_close: Callable[[], None] | None = None,
    ) -> None:
        self.config = config
        self._factory = api_factory
        self._camera_factory = camera_factory
        self._on_close = on_close  # called once by close(), e.g. to stop the stand-in's rig
        self.apis: dict[str, Any] = {}
        self.cameras: dict[str, Camera] = {}  # started by connect(), in CAMERA_NAMES order
        self._hold_action: np.ndarray | None = None  # what the arms hold while nothing is sent
        self._last_obs: Observation | None = None  # the last full report, answered while a fault holds
        self._connected = False
        self._lock = threading.Lock()
        self._fault: ControllerFault | None = None  # the first fault since the last resume
        self._held = True  # start-up: no motion until resume()
        self._gripper_cmd = {arm: 0.0 for arm in ARMS}
        self._gripper_sent: dict[str, float | None] = {arm: None for arm in ARMS}
        self._t0 = time.monotonic()
        self._last_report: dict[str, tuple[float, np.ndarray, np.ndarray, float]] = {}
        self._base_rot = {arm: pin.exp3(np.asarray(config.arm(arm).base_rotvec, float)) for arm in ARMS}
        self._base_pos = {arm: np.asarray(config.arm(arm).base_position, float) for arm in ARMS}
        lows, highs = [], []
        for arm in ARMS:
            ws = config.arm(arm).workspace
            lows.append(np.concatenate([ws.low, [-np.pi] * 3, [0.0]]))
            highs.append(np.concatenate([ws.high, [np.pi] * 3, [1.0]]))
        self._action_spec = ActionSpec(
            shape=(ACTION_DIM,),
            low=np.concatenate(lows).astype(np.float32),
            high=np.concatenate(highs).astype(np.float32),
            names=tuple(f"{arm}.{n}" for arm in ARMS for n in ("x", "y", "z", "rx", "ry", "rz", "gripper")),
        )
        max_step = min(config.arm(arm).max_tcp_speed for arm in ARMS) / config.control_hz
        self.safety = SafetyFilter(SafetyConfig.from_bounds(self._action_spec.low, self._action_spec.high,
                                                            max_translation=max_step))

    # --- lifecycle ---------------------------------------------------------------------------
    def connect(self) -> None:
        """Open both connections and set the controller's limits; the arms stay held."""
        if self._connected:
            return
        for arm in ARMS:
            api = self._factory(self.config.arm(arm).ip)
            self.apis[arm] = api
            api.register_connect_changed_callback(lambda d, arm=arm: self._on_connect_changed(arm, d))
            api.register_error_warn_changed_callback(lambda d, arm=arm: self._on_error_warn(arm, d))
            api.register_state_changed_callback(lambda d, arm=arm: self._on_state(arm, d))
            if not api.connected:
                raise ControllerFault(arm, "connection", -1, f"cannot connect to {self.config.arm(arm).ip}")
            self._configure(arm, api)
        self._connected = True
        self._held = True
        self._hold_action = self._read_action()
        self._start_cameras()
        self._last_obs = self._observe()

    def _start_cameras(self) -> None:
        for name in (n for n in CAMERA_NAMES if n in self.config.cameras):
            camera = self._camera_factory(name, self.config.cameras[name])
            camera.start()
            self.cameras[name] = camera

    def _configure(self, arm: str, api: Any) -> None:
        c = self.config.arm(arm)
        offset = [v * 1000.0 for v in c.tcp_offset[:3]] + list(c.tcp_offset[3:])
        self._check(arm, api.set_tcp_offset(offset, is_radian=True, wait=True))
        self._check(arm, api.set_collision_sensitivity(c.collision_sensitivity))
        self._check(arm, api.set_tcp_maxacc(c.max_tcp_acc * 1000.0))
        if c.reduced_mode:
            self._check(arm, api.set_reduced_max_tcp_speed(c.max_tcp_speed * 1000.0))
            self._check(arm, api.set_reduced_mode(True))
        self._check(arm, api.set_gripper_mode(0))
        self._check(arm, api.set_gripper_enable(True))
        self._check(arm, api.set_gripper_speed(c.gripper.speed))

    def close(self) -> None:
        """Stop both arms where they are and disconnect; safe to call twice."""
        for api in self.apis.values():
            if api.connected:
                api.set_state(4)
                api.disconnect()
        self.apis = {}
        for camera in self.cameras.values():
            camera.stop()
        self.cameras = {}
        self._connected = False
        self._held = True
        if self._on_close is not None:
            on_close, self._on_close = self._on_close, None
            on_close()

    @property
    def is_connected(self) -> bool:
        """True between ``connect()`` and ``close()``."""
        return self._connected

    def _require(self) -> None:
        if not self._connected:
            raise NotConnected("the xArm backend is not connected; call connect() first")

    # --- faults and holding ------------------------------------------------------------------
    def _on_connect_changed(self, arm: str, data: dict) -> None:
        if not data.get("connected", True):
            self._record_fault(ControllerFault(arm, "connection", -1, "connection to the controller lost"))

    def _on_error_warn(self, arm: str, data: dict) -> None:
        fault = self._code_fault(arm, int(data.get("error_code", 0)), int(data.get("warn_code", 0)))
        if fault is not None:
            self._record_fault(fault)

    def _on_state(self, arm: str, data: dict) -> None:
        if data.get("state") == 4 and not self._held:
            api = self.apis.get(arm)
            # the report that says state 4 usually carries the code that caused it
            fault = self._code_fault(arm, api.error_code, api.warn_code) if api is not None else None
            self._record_fault(fault or ControllerFault(arm, "stopped", 4, "controller stopped the arm (state 4)"))

    @staticmethod
    def _code_fault(arm: str, error: int, warn: int) -> ControllerFault | None:
        if error:
            kind = "emergency_stop" if error == 2 else "error"
            return ControllerFault(arm, kind, error, controller_message(kind, error))
        if warn:
            return ControllerFault(arm, "warning", warn, controller_message("warning", warn))
        return None

    def _record_fault(self, fault: ControllerFault) -> None:
        """Hold both arms now (also from SDK callback threads) and keep the first fault."""
        with self._lock:
            # a code says more than "stopped": the controller may report state 4 before its code
            if self._fault is None or (self._fault.kind == "stopped" and fault.kind != "stopped"):
                self._fault = fault
            was_held, self._held = self._held, True
        if not was_held:
            for api in self.apis.values():
                if api.connected:
                    api.set_state(4)  # stop and drop the controller's command cache

    def _poll(self) -> None:
        """Check what the SDK's report thread keeps current (no round trip) on both arms."""
        for arm, api in self.apis.items():
            if not api.connected:
                self._record_fault(ControllerFault(arm, "connection", -1, "connection to the controller lost"))
            fault = self._code_fault(arm, api.error_code, api.warn_code)
            if fault is not None:
                self._record_fault(fault)
            elif api.state == 4 and not self._held:
                self._record_fault(ControllerFault(arm, "stopped", 4, "controller stopped the arm (state 4)"))

    def _check(self, arm: str, code: int) -> None:
        if code != 0:
            api = self.apis.get(arm)
            fault = None
            if api is not None and api.connected:
                fault = self._code_fault(arm, api.error_code, api.warn_code)
            if fault is None:
                kind = "connection" if code == -1 else "api"
                fault = ControllerFault(arm, kind, code, controller_message("api", code))
            self._record_fault(fault)
            raise self._fault or fault

    @property
    def held(self) -> bool:
        """True while the arms are held (start-up or after a fault) and ``act`` refuses to move."""
        return self._held

    @property
    def fault(self) -> ControllerFault | None:
        """The fault that holds the arms, or None (start-up hold or running)."""
        return self._fault

    def hold_reason(self) -> str | None:
        """The fault with the SDK's code and message, the start-up hold, or None while running."""
        fault = self._fault
        if fault is not None:
            return str(fault)
        if not self._connected:
            return "the arms are not connected"
        return "the arms are held: press Resume in the console to let them move" if self._held else None

    def resume(self) -> None:
        """The operator's button: clear errors, enable motion, enter servo mode, start from here.

        Raises ``ControllerFault`` when a controller refuses (e.g. the emergency stop still pressed).
        """
        self._require()
        with self._lock:
            self._fault = None
        for arm, api in self.apis.items():
            if not api.connected:
                raise ControllerFault(arm, "connection", -1, "connection to the controller lost")
            self._check(arm, api.clean_error())
            self._check(arm, api.clean_warn())
            self._check(arm, api.motion_enable(True))
            self._check(arm, api.set_mode(1))
            self._check(arm, api.set_state(0))
            fault = self._code_fault(arm, api.error_code, api.warn_code)
            if fault is not None:
                self._record_fault(fault)
                raise fault
        self._gripper_sent = {arm: None for arm in ARMS}
        self._hold_action = self._read_action()
        self.safety.reset(self._hold_action)
        with self._lock:
            self._held = False

    def move_home(self, clear_errors: bool = False, timeout: float = 120.0) -> None:
        """Move both arms together to the config's ``home_joints`` at its joint speed and acceleration.

        Position mode (``set_mode(0)``, ``set_servo_angle``); the arms are held afterwards, so the
        station still waits for the operator's Resume. A controller error refuses (``ControllerFault``)
        unless ``clear_errors``; a fault during the move stops both arms and raises.
        """
        self._require()
        self._poll()
        if clear_errors:
            with self._lock:
                self._fault = None
            for arm, api in self.apis.items():
                self._check(arm, api.clean_error())
                self._check(arm, api.clean_warn())
        self._poll()
        if self._fault is not None:
            raise self._fault
        with self._lock:
            self._held = True
        for arm, api in self.apis.items():
            self._check(arm, api.motion_enable(True))
            self._check(arm, api.set_mode(0))
            self._check(arm, api.set_state(0))
        for arm, api in self.apis.items():
            c = self.config.arm(arm)
            self._check(arm, api.set_servo_angle(angle=list(c.home_joints), speed=c.max_joint_speed,
                                                 mvacc=c.max_joint_acc, is_radian=True, wait=False))
        self._wait_home(timeout)

    def _wait_home(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while True:
            self._poll()
            if self._fault is not None:
                raise self._fault
            errors = []
            for arm, api in self.apis.items():
                code, q = api.get_servo_angle(is_radian=True)
                self._check(arm, code)
                errors.append(np.abs(np.asarray(q[:7]) - self.config.arm(arm).home_joints).max())
            if max(errors) < HOME_TOLERANCE:
                break
            if time.monotonic() > deadline:
                self._record_fault(ControllerFault(ARMS[int(np.argmax(errors))], "api", 3,
                                                   f"not home after {timeout:.0f} s"))
                raise self._fault
            time.sleep(0.02)
        for api in self.apis.values():
            api.set_state(4)  # stopped at home; servo mode again only on resume()

    def arm_status(self, arm: str) -> ArmStatus:
        """Read one controller's state, codes, joints, tool pose and gripper; sends no motion."""
        self._require()
        api = self.apis[arm]
        error, warn = api.error_code, api.warn_code
        fault = self._code_fault(arm, error, warn)
        if not api.connected:
            return ArmStatus(arm, self.config.arm(arm).ip, False, api.state, api.mode, error, warn,
                             "not connected", (), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
        code, joints = api.get_servo_angle(is_radian=True)
        self._check(arm, code)
        p, rot = self._read_tool(arm)
        return ArmStatus(
            arm=arm, ip=self.config.arm(arm).ip, connected=True, state=api.state, mode=api.mode,
            error_code=error, warn_code=warn, message=fault.sdk_message if fault else "",
            joints=tuple(float(q) for q in joints[:7]), tool_position=tuple(float(v) for v in p),
            tool_rotvec=tuple(float(v) for v in pin.log3(rot @ R_DOWN.T)), gripper_opening=self._gripper_opening(arm),
        )

    # --- frames ------------------------------------------------------------------------------
    def _read_tool(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """Tool position (m) and rotation in the arm's action frame, from the controller's report."""
        api = self.apis[arm]
        code, pose = api.get_position_aa(is_radian=True)
        self._check(arm, code)
        rb = self._base_rot[arm]
        return rb @ (np.asarray(pose[:3], float) / 1000.0), rb @ pin.exp3(np.asarray(pose[3:6], float))

    def _gripper_opening(self, arm: str) -> float:
        g = self.config.arm(arm).gripper
        code, pos = self.apis[arm].get_gripper_position()
        self._check(arm, code)
        frac = (float(pos) - g.closed_position) / (g.open_position - g.closed_position)
        return float(np.clip(frac, 0.0, 1.0) * g.max_opening)

    # --- Backend -----------------------------------------------------------------------------
    @property
    def observation_spec(self) -> ObservationSpec:
        """The simulator's state names; no privileged state; each configured camera at its mode."""
        cams = {n: (self.config.cameras[n].height, self.config.cameras[n].width, 3)
                for n in CAMERA_NAMES if n in self.config.cameras}
        return ObservationSpec(state_names=STATE_NAMES, privileged_names=(), cameras=cams)

    @property
    def action_spec(self) -> ActionSpec:
        """Per arm: the config's workspace box, rotation vector in [-pi, pi], gripper in [0, 1]."""
        return self._action_spec

    @property
    def camera_names(self) -> tuple[str, ...]:
        """The config's cameras, in ``CAMERA_NAMES`` order."""
        return tuple(n for n in CAMERA_NAMES if n in self.config.cameras)

    def camera_intrinsics(self, name: str) -> CameraIntrinsics:
        """The config's calibration of camera ``name``; ``UnknownCamera`` if absent or uncalibrated."""
        cam = self.config.cameras.get(name)
        intrinsics = cam.camera_intrinsics() if cam is not None else None
        if intrinsics is None:
            raise UnknownCamera(name, tuple(n for n in self.camera_names if self.config.cameras[n].intrinsics))
        return intrinsics

    @property
    def control_hz(self) -> float:
        """The servo command rate from the config (Hz)."""
        return self.config.control_hz

    def task_state(self) -> TaskState:
        """A real station has no task detectors (the operator labels progress); a hold fails the episode."""
        reason = self.hold_reason()
        return TaskState(subtask=0, progress=0, n_subtasks=len(SUBTASKS), subtask_names=SUBTASKS, success=False,
                         failed=reason is not None, failure_reason=reason)

    def reset(self, seed: int | None = None) -> Observation:
        """A new episode on the real arms: nothing is randomised or moved; the current observation."""
        self._require()
        return self.observe()

    def observe(self) -> Observation:
        """Tool poses, velocities (from successive reports), gripper openings and the cameras' newest frames.

        While a fault holds the arms and a controller cannot be read, the last full observation.
        """
        self._require()
        try:
            obs = self._observe()
        except ControllerFault:
            if self._last_obs is None:
                raise
            return self._last_obs
        self._last_obs = obs
        return obs

    def _observe(self) -> Observation:
        out = np.zeros(len(STATE_NAMES))
        now = time.monotonic()
        world = {}
        for k, arm in enumerate(ARMS):
            p, rot = self._read_tool(arm)
            opening = self._gripper_opening(arm)
            prev = self._last_report.get(arm)
            v = w = np.zeros(3)
            dop = 0.0
            if prev is not None and now - prev[0] > 1e-4:
                dt = now - prev[0]
                v, w = (p - prev[1]) / dt, pin.log3(rot @ prev[2].T) / dt
                dop = (opening - prev[3]) / dt
            self._last_report[arm] = (now, p, rot, opening)
            s = _ARM_STATE * k
            out[s : s + 3] = p
            out[s + 3 : s + 6] = pin.log3(rot @ R_DOWN.T)
            out[s + 6 : s + 9] = v
            out[s + 9 : s + 12] = w
            out[s + 12 : s + 16] = (opening, dop, 0.0, self._gripper_cmd[arm])  # no finger force on the xArm Gripper
            world[arm] = (self._base_pos[arm] + p, rot)
        (pl, rl), (pr, rr) = world["left"], world["right"]
        s = _ARM_STATE * len(ARMS)
        out[s : s + 3] = pr - pl
        out[s + 3 : s + 6] = pin.log3(rl.T @ rr)
        out[s + 6] = float(np.linalg.norm(pr - pl))
        images, times = self._frames()
        return Observation(state=out.astype(np.float32), privileged=np.zeros(0, np.float32), t_sim=now - self._t0,
                           images=images, image_times=times)

    def _frames(self) -> tuple[dict[str, np.ndarray], dict[str, float]]:
        """Each camera's newest frame (no waiting) and its capture time on the observation clock."""
        images, times = {}, {}
        for name, camera in self.cameras.items():
            frame = camera.latest()
            if frame is not None:
                images[name], times[name] = frame.image, frame.t_capture - self._t0
        return images, times

    def current_action(self) -> np.ndarray:
        """The action that holds both tools where the controllers report them (while a fault holds: last sent)."""
        self._require()
        try:
            return self._read_action()
        except ControllerFault:
            if self._hold_action is None or self._fault is None:
                raise
            return self._hold_action.copy()

    def _read_action(self) -> np.ndarray:
        parts = []
        for arm in ARMS:
            p, rot = self._read_tool(arm)
            parts += [p, pin.log3(rot @ R_DOWN.T), [self._gripper_cmd[arm]]]
        return np.concatenate(parts)

    def act(self, action: np.ndarray) -> AppliedAction:
        """Send one servo target per arm after the safety filter.

        While the arms are held nothing is sent: the returned action is the one they hold, and
        ``hold_reason()`` / ``task_state()`` say why (a station ends its episode at the next tick
        and files the reason). A fault found on this tick holds both arms the same way.
        """
        self._require()
        requested = validate_action(action)
        self._poll()
        if self._held:
            return self._held_action(requested)
        safe = self.safety.filter(requested, Actor.POLICY).action
        pos_clipped, grip_clipped = [], []
        try:
            for k, arm in enumerate(ARMS):
                s = ARM_ACTION_DIM * k
                lo, hi = self._action_spec.low[s : s + 3], self._action_spec.high[s : s + 3]
                pos_clipped.append(bool(np.any(requested[s : s + 3] < lo) or np.any(requested[s : s + 3] > hi)))
                grip_clipped.append(not 0.0 <= requested[s + 6] <= 1.0)
                started = time.monotonic()
                self._send(arm, safe[s : s + ARM_ACTION_DIM])
                self._check_latency(arm, time.monotonic() - started)
        except ControllerFault:
            return self._held_action(requested)
        self._hold_action = safe.copy()
        return AppliedAction(action=safe.astype(np.float32), position_clipped=tuple(pos_clipped),
                             gripper_clipped=tuple(grip_clipped), requested=requested.astype(np.float32))

    def _held_action(self, requested: np.ndarray) -> AppliedAction:
        hold = self._hold_action if self._hold_action is not None else requested
        return AppliedAction(action=hold.astype(np.float32), position_clipped=(False, False),
                             gripper_clipped=(False, False), requested=requested.astype(np.float32))

    def _check_latency(self, arm: str, seconds: float) -> None:
        limit = self.config.max_command_latency
        if seconds > limit:
            fault = ControllerFault(arm, "latency", 0, f"a servo command took {seconds * 1000:.0f} ms "
                                                       f"(limit {limit * 1000:.0f} ms): the link is unreliable")
            self._record_fault(fault)
            raise fault

    def _send(self, arm: str, a: np.ndarray) -> None:
        c = self.config.arm(arm)
        rb = self._base_rot[arm]
        pos = rb.T @ a[:3] * 1000.0
        aa = pin.log3(rb.T @ pin.exp3(a[3:6]) @ R_DOWN)
        api = self.apis[arm]
        self._check(arm, api.set_servo_cartesian_aa([*pos.tolist(), *aa.tolist()], speed=c.max_tcp_speed * 1000.0,
                                                    mvacc=c.max_tcp_acc * 1000.0, is_radian=True))
        g = float(a[6])
        self._gripper_cmd[arm] = g
        sent = self._gripper_sent[arm]
        if sent is None or abs(g - sent) >= GRIPPER_DEADBAND:
            pulses = c.gripper.open_position + g * (c.gripper.closed_position - c.gripper.open_position)
            self._check(arm, api.set_gripper_position(pulses, wait=False, speed=c.gripper.speed))
            self._gripper_sent[arm] = g


def xarm_backend(config: RobotConfig, stand_in: bool = False, **rig_options: float) -> XArmBackend:
    """The backend for ``config``: real SDK connections, or with ``stand_in`` (or the config's
    ``stand_in``) the MuJoCo stand-in for both controllers, whose rig stops when the backend closes."""
    if not (stand_in or config.stand_in):
        return XArmBackend(config)
    from rac_core.robot.stand_in import stand_in_factory

    rig, factory = stand_in_factory({arm: config.arm(arm).ip for arm in ARMS}, **rig_options)
    return XArmBackend(config, api_factory=factory, on_close=rig.close)
