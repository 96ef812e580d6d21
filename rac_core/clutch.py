"""Relative clutch mapping from VR controllers to end-effector targets (DESIGN.md "Clutch mapping").

No global alignment between the headset and the robot is needed. For one arm:

- At engagement (``t = 0``) latch the controller pose in the headset frame ``T_v_c0`` and the
  arm's current commanded end-effector target ``T_b_e0`` (robot base frame ``b``).
- Afterwards the controller's motion relative to the latch is
  ``T_c0_c(t) = inv(T_v_c0) @ T_v_c(t) = (R_k, p_k)``.
- Each tick uses the increments ``dp_k = p_k - p_(k-1)`` and ``dR_k = R_(k-1)^T R_k`` (``p_0 = 0``,
  ``R_0 = I``). They are expressed in the latched controller frame ``c0`` and the previous
  controller frame respectively; mapped into the robot base frame with the configured
  headset-to-base rotation ``R_b_v``::

      dp_b = s * R_b_v R_v_c0 dp_k                         (= s * R_b_v (p_v_c(k) - p_v_c(k-1)))
      dR_b = R_b_v (R_v_c(k-1) dR_k R_v_c(k-1)^T) R_b_v^T  (= R_b_v R_v_c(k) R_v_c(k-1)^T R_b_v^T)

  and applied to the target: ``p_e <- p_e + dp_b``, ``R_e <- exp(r * log(dR_b)) R_e``
  (``s`` the translation scale, ``r`` the rotation scale). Rotating the controller about the
  headset's vertical therefore turns the gripper about the robot base's vertical, in place.

Properties (tested as axioms in ``tests/rac_core/test_clutch.py``): engaging produces no jump;
moving the controller while released and re-engaging produces no jump; increments compose to the
total relative motion (with ``r = 1``, ``T_b_e(t) = (R_b_v R_v_c(t) R_v_c0^T R_b_v^T R_e0,
p_e0 + s R_b_v (p_v_c(t) - p_v_c0))``); a pure controller translation gives the same robot
translation times the scale.

Why increments instead of the closed form: the target may be changed from outside between ticks
(the safety filter clips it to the workspace, :meth:`ArmClutch.rebase`); increments then continue
from the clipped target instead of winding up behind the clip.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from rac_core.backend import ACTION_DIM, ARM_ACTION_DIM, ARMS
from rac_core.errors import Conflict, InvalidInput
from rac_core.se3 import SE3, SO3
from rac_core.teleop import Hand, TeleopSample


@dataclass(frozen=True)
class ClutchConfig:
    """How controller motion maps to end-effector motion."""

    translation_scale: float = 1.0  # robot metres per controller metre
    rotation_scale: float = 1.0  # robot radians per controller radian
    headset_to_base: SO3 = field(default_factory=SO3.identity)  # R_b_v: headset reference axes in the robot base frame

    def __post_init__(self) -> None:
        for name in ("translation_scale", "rotation_scale"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InvalidInput(f"{name} must be a positive finite number, got {value}", field=name)


class ArmClutch:
    """The clutch of one arm: latches on :meth:`engage`, integrates increments on :meth:`update`."""

    def __init__(self, config: ClutchConfig | None = None) -> None:
        self.config = config or ClutchConfig()
        self._latch: SE3 | None = None  # T_v_c0
        self._previous: SE3 | None = None  # T_v_c(k-1)
        self._target: SE3 | None = None  # T_b_e, the commanded end-effector target

    @property
    def engaged(self) -> bool:
        """Whether the human currently drives this arm."""
        return self._latch is not None

    @property
    def target(self) -> SE3:
        """The current end-effector target (robot base frame); only while engaged."""
        if self._target is None:
            raise Conflict("the clutch is released; it has no target")
        return self._target

    def engage(self, controller: SE3, ee_target: SE3) -> SE3:
        """Latch ``T_v_c0 = controller`` and ``T_b_e0 = ee_target``; returns ``ee_target`` (no jump)."""
        self._latch = controller
        self._previous = controller  # T_v_c(k-1); at k = 1 that is the latch (p_0 = 0, R_0 = I)
        self._target = ee_target
        return ee_target

    def update(self, controller: SE3) -> SE3:
        """Apply this tick's increment of the controller pose ``T_v_c(k)``; returns the new target."""
        if self._latch is None or self._previous is None or self._target is None:
            raise Conflict("update() needs an engaged clutch; call engage() first")
        # The increments dp_k, dR_k of T_c0_c, mapped to the base frame, in their equivalent
        # headset-frame form (module docstring): no need to form T_c0_c explicitly.
        r_b_v = self.config.headset_to_base
        dp_v = controller.translation - self._previous.translation  # = R_v_c0 dp_k
        dR_v = controller.rotation @ self._previous.rotation.inverse()  # = R_v_c(k-1) dR_k R_v_c(k-1)^T
        dp_b = self.config.translation_scale * (r_b_v @ dp_v)
        dR_b = r_b_v @ dR_v @ r_b_v.inverse()
        if self.config.rotation_scale != 1.0:
            dR_b = SO3.exp(self.config.rotation_scale * dR_b.log())
        self._previous = controller
        self._target = SE3._trusted(dR_b @ self._target.rotation, self._target.translation + dp_b)
        return self._target

    def rebase(self, ee_target: SE3) -> None:
        """Continue from ``ee_target`` (e.g. the target after safety clipping) without re-latching."""
        if self._latch is None:
            raise Conflict("rebase() needs an engaged clutch")
        self._target = ee_target

    def release(self) -> None:
        """Stop driving; the next :meth:`engage` latches afresh."""
        self._latch = None
        self._previous = None
        self._target = None


def arm_pose(action: np.ndarray, arm: str) -> SE3:
    """The end-effector target of ``arm`` in a 14-D action."""
    i = ARMS.index(arm) * ARM_ACTION_DIM
    return SE3.from_pos_rotvec(np.asarray(action, dtype=np.float64)[i : i + 6])


def arm_gripper(action: np.ndarray, arm: str) -> float:
    """The gripper command of ``arm`` in a 14-D action."""
    return float(action[ARMS.index(arm) * ARM_ACTION_DIM + 6])


def make_action(poses: Mapping[str, SE3], grippers: Mapping[str, float]) -> np.ndarray:
    """Assemble a 14-D action ``[left(x y z rx ry rz g), right(...)]`` from per-arm parts."""
    action = np.empty(ACTION_DIM, dtype=np.float64)
    for a, arm in enumerate(ARMS):
        i = a * ARM_ACTION_DIM
        action[i : i + 6] = poses[arm].as_pos_rotvec()
        action[i + 6] = grippers[arm]
    return action


class BimanualClutch:
    """One :class:`ArmClutch` per hand, turning teleop samples into 14-D human actions.

    Per hand: grip pressed -> latch at the currently commanded target; grip held -> increments;
    grip released or controller lost -> the arm holds its commanded target and gripper. The
    trigger commands the gripper only while that hand's clutch is engaged, and only after it has
    "picked up" the commanded opening (came within ``GRIPPER_PICKUP`` of it): taking over an arm
    that holds an object with the trigger released must not drop the object.
    """

    GRIPPER_PICKUP = 0.1  # gripper units: trigger-to-command distance at which the trigger takes over

    def __init__(self, config: ClutchConfig | None = None) -> None:
        self.config = config or ClutchConfig()
        self.arms = {hand: ArmClutch(self.config) for hand in Hand}
        self._picked_up = {hand: False for hand in Hand}

    @property
    def engaged(self) -> bool:
        """Whether any hand drives its arm."""
        return any(c.engaged for c in self.arms.values())

    def release(self) -> None:
        """Release both arms (episode end, stale input, hand-back)."""
        for hand, clutch in self.arms.items():
            clutch.release()
            self._picked_up[hand] = False

    def command(self, sample: TeleopSample | None, commanded: np.ndarray) -> np.ndarray:
        """The human's action for this tick, given the action commanded last tick.

        ``commanded`` should be the safety filter's last output (``SafetyFilter.last_action``):
        latching there makes the first human target the current commanded one, and rebasing on it
        every tick keeps a clipped target from winding up.
        """
        poses = {arm: arm_pose(commanded, arm) for arm in ARMS}
        grippers = {arm: arm_gripper(commanded, arm) for arm in ARMS}
        for hand, clutch in self.arms.items():
            state = sample.controllers.get(hand) if sample is not None else None
            if state is None or not state.grip:
                clutch.release()
                self._picked_up[hand] = False
                continue
            if not clutch.engaged:
                poses[hand] = clutch.engage(state.pose, poses[hand])
            else:
                clutch.rebase(poses[hand])
                poses[hand] = clutch.update(state.pose)
            if abs(state.trigger - grippers[hand]) <= self.GRIPPER_PICKUP:
                self._picked_up[hand] = True
            if self._picked_up[hand]:
                grippers[hand] = state.trigger
        return make_action(poses, grippers)
