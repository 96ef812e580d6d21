"""The desktop teleop device: one viser transform gizmo per arm and a clutch button.

An operator without a headset drags the gizmos in the console's 3D view. The console feeds the
gizmo poses, the clutch button and the gripper sliders into a :class:`GizmoTeleopDevice`, which
the station polls like any other :class:`~rac_core.teleop.TeleopDevice`; the station's relative
clutch mapping (``rac_core.clutch``) then moves each end effector by the gizmo's motion since the
clutch was engaged, so engaging never makes the robot jump, wherever the gizmo happens to be.

Gizmo poses are given in world coordinates. Each arm's base frame has the world's orientation
(``rac_core.sim.physics.Physics.tcp_pose_base``), and the clutch uses only pose *increments*.
The station's clutch maps "headset" axes to the base with ``ClutchConfig.headset_to_base``
(``R_b_v``, set for the WebXR page's axes); the device therefore reports each gizmo pose as
``R_b_v^T @ T_world_gizmo``, and the clutch turns it back: a gizmo dragged by ``d`` metres moves
its end-effector target by ``d`` metres in the same world direction, and a gizmo turned about an
axis turns the tool about the same world axis, whatever ``R_b_v`` is.

Freshness: the station holds the arms when the input of an engaged clutch goes stale. A gizmo
that is not being dragged still means "stay here", so while the clutch is engaged the console
calls :meth:`GizmoTeleopDevice.heartbeat` at its refresh rate (50 Hz); when the browser that
drives it disconnects the console releases the clutch at once, and if the heartbeats stop the
station holds after ``HEARTBEAT_TIMEOUT_S``. That is longer than a headset stream's 100 ms
(``rac_core.teleop.STALE_AFTER_S``): the heartbeat is a thread in this process, which a busy
machine can hold up for a tenth of a second now and then (seen in the browser tests), while a
lost browser is noticed by its disconnection, not by the heartbeat. While the clutch is released
the device does not heartbeat, so a headset on ``/ws/teleop`` (whose samples are fresher) is not
overridden by an idle gizmo.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from rac_core.errors import InvalidInput
from rac_core.se3 import SE3, SO3
from rac_core.teleop import ControllerState, Hand, TeleopDevice, TeleopSample

HEARTBEAT_TIMEOUT_S = 0.5  # an engaged gizmo without a heartbeat for this long is stale: the station holds (s)


class InvalidGizmoPose(InvalidInput):
    """A gizmo pose that is not finite or whose quaternion is not unit norm; it changes nothing."""


def pose_from_viser(position: Sequence[float], wxyz: Sequence[float]) -> SE3:
    """An SE3 from a viser pose (position in metres, quaternion scalar-first)."""
    p = np.asarray(position, dtype=np.float64).reshape(-1)
    q = np.asarray(wxyz, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or q.shape != (4,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise InvalidGizmoPose(f"gizmo pose must be a finite position (3) and wxyz (4), got {p!r}, {q!r}")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 0.05:
        raise InvalidGizmoPose(f"gizmo quaternion must have unit norm (|q| = {norm:.4g})")
    return SE3(SO3(q / norm), p)


class GizmoTeleopDevice(TeleopDevice):
    """Teleop samples from the console's transform gizmos (one per arm) and clutch button.

    Thread-safe: the console's callback threads write, the control loop reads :meth:`latest`.
    Both arms are driven while the clutch is engaged (like holding both grips on a headset); the
    gripper sliders act as the triggers. A released gizmo's sample keeps the time of the release:
    moving it (or its slider) updates the sample without making it fresher, so it never takes over
    from a headset that drives the same station (the station follows the freshest sample).
    """

    def __init__(self, headset_to_base: SO3 | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        # R_b_v of the station's clutch; poses are reported in its "headset" axes
        self._base_to_headset = SE3.from_rotation((headset_to_base or SO3.identity()).inverse())
        self._lock = threading.Lock()
        self._connected = False
        self._poses: dict[Hand, SE3] = {}
        self._grippers: dict[Hand, float] = {hand: 0.0 for hand in Hand}
        self._engaged = False
        self._seq = 0
        self._latest: TeleopSample | None = None
        self.driver: int | None = None  # viser client id of the browser that drives the gizmos

    # -- TeleopDevice ----------------------------------------------------------------------------
    def connect(self) -> None:
        """Accept input from the console."""
        with self._lock:
            self._connected = True

    def disconnect(self) -> None:
        """Release the clutch and stop accepting input (the browser left)."""
        with self._lock:
            if self._engaged:
                self._engaged = False
                self._publish_locked()
            self._connected = False
            self.driver = None

    @property
    def is_connected(self) -> bool:
        """Whether a console browser drives the gizmos."""
        return self._connected

    def latest(self) -> TeleopSample | None:
        """The newest sample (None until both gizmos have a pose)."""
        with self._lock:
            return self._latest

    # -- input from the console ------------------------------------------------------------------
    @property
    def engaged(self) -> bool:
        """Whether the gizmo clutch is engaged."""
        return self._engaged

    def set_pose(self, hand: Hand | str, position: Sequence[float], wxyz: Sequence[float]) -> None:
        """The gizmo of ``hand`` moved to ``position`` / ``wxyz`` (world frame)."""
        pose = pose_from_viser(position, wxyz)
        with self._lock:
            self._poses[Hand(hand)] = self._base_to_headset @ pose
            self._publish_locked(fresh=self._engaged)

    def set_gripper(self, hand: Hand | str, value: float) -> None:
        """Gripper command of ``hand``: 0 open .. 1 closed."""
        v = float(value)
        if not (np.isfinite(v) and 0.0 <= v <= 1.0):
            raise InvalidInput(f"gripper command must be in [0, 1], got {value!r}", field="gripper")
        with self._lock:
            self._grippers[Hand(hand)] = v
            self._publish_locked(fresh=self._engaged)

    def set_clutch(self, engaged: bool) -> None:
        """Engage (True) or release (False) the gizmo clutch."""
        with self._lock:
            self._engaged = bool(engaged)
            self._publish_locked()

    def heartbeat(self) -> None:
        """The driving browser is still there: re-stamp the sample while the clutch is engaged."""
        with self._lock:
            if self._engaged:
                self._publish_locked()

    def _publish_locked(self, fresh: bool = True) -> None:
        # fresh: stamped now; otherwise the sample keeps the previous one's time (a released gizmo)
        if not self._connected or set(self._poses) != set(Hand):
            return
        self._seq += 1
        controllers = {
            hand: ControllerState(
                pose=self._poses[hand], grip=self._engaged, trigger=self._grippers[hand], a_x=False, b_y=False
            )
            for hand in Hand
        }
        now = self._clock() if fresh or self._latest is None else self._latest.t_received
        self._latest = TeleopSample(controllers, seq=self._seq, t_client=time.time(), t_received=now, source="gizmo",
                                    stale_after_s=HEARTBEAT_TIMEOUT_S)
