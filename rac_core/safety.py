"""The safety filter between every action source (policy, human, scripted operator) and the backend.

Per tick, in this order, for each arm of the 14-D action ``[x y z rx ry rz gripper] x (left, right)``:

1. **non-finite**: an action with NaN/inf anywhere is refused whole; the last safe action is held.
2. **hand-over**: on the first tick after the actor changed (policy <-> human), a target further
   than ``handover_translation`` / ``handover_rotation`` from the current commanded target is
   replaced by the commanded target (the new source starts where the robot is commanded to be;
   the clutch latches there anyway, a policy's stale chunk would jump).
3. **workspace**: the target position is clipped to the arm's box (robot base frame).
4. **rates**: the step from the last commanded target is limited to ``max_translation`` metres,
   ``max_rotation`` radians (geodesic, direction kept) and ``max_gripper`` per tick.
5. **gripper range**: the gripper command is clipped to ``[0, 1]``.

Since the last commanded target lies in the (convex) box, a rate-limited step towards a clipped
target stays inside it. Every limit that acted is reported for the frame, and counted per episode.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from rac_core.backend import ARM_ACTION_DIM, ARMS, action_array, validate_action
from rac_core.errors import Conflict, InvalidInput
from rac_core.se3 import SO3, vector_norm
from rac_core.vocabulary import Actor


class SafetyLimit(StrEnum):
    """A limit of the safety filter (stored per frame as the ``safety`` flags)."""

    NON_FINITE = "non_finite"
    HANDOVER = "handover"
    WORKSPACE = "workspace"
    TRANSLATION_RATE = "translation_rate"
    ROTATION_RATE = "rotation_rate"
    GRIPPER_RATE = "gripper_rate"
    GRIPPER_RANGE = "gripper_range"


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of the safety filter; rates are per control tick (60 Hz by default)."""

    # Defaults equal the simulator's reachable box; a station takes them from its backend's
    # ActionSpec with SafetyConfig.from_bounds.
    workspace_low: tuple[tuple[float, float, float], ...] = ((0.05, -0.75, 0.005),) * 2  # per arm, m, base frame
    workspace_high: tuple[tuple[float, float, float], ...] = ((0.75, 0.75, 0.6),) * 2  # per arm, m, base frame
    max_translation: float = 0.01  # metres per tick (0.6 m/s at 60 Hz)
    max_rotation: float = 0.05  # radians per tick (3 rad/s at 60 Hz)
    max_gripper: float = 0.2  # gripper units (0 open .. 1 closed) per tick (full close in 5 ticks)
    handover_translation: float = 0.02  # metres: a larger gap at a policy<->human switch is refused
    handover_rotation: float = 0.1  # radians: same, for orientation

    def __post_init__(self) -> None:
        low, high = np.asarray(self.workspace_low, float), np.asarray(self.workspace_high, float)
        if low.shape != (len(ARMS), 3) or high.shape != (len(ARMS), 3) or not np.all(low < high):
            raise InvalidInput("workspace_low/high must be one (x, y, z) per arm with low < high")
        for name in ("max_translation", "max_rotation", "max_gripper", "handover_translation", "handover_rotation"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InvalidInput(f"{name} must be positive and finite, got {value}", field=name)

    @classmethod
    def from_bounds(cls, low: np.ndarray, high: np.ndarray, **limits: float) -> SafetyConfig:
        """Take the workspace box from a backend's ``ActionSpec`` bounds (position entries per arm)."""
        idx = [slice(a * ARM_ACTION_DIM, a * ARM_ACTION_DIM + 3) for a in range(len(ARMS))]
        return cls(
            workspace_low=tuple(tuple(float(v) for v in np.asarray(low)[s]) for s in idx),
            workspace_high=tuple(tuple(float(v) for v in np.asarray(high)[s]) for s in idx),
            **limits,
        )


@dataclass(frozen=True)
class SafetyResult:
    """The action to send and the limits that changed it."""

    action: np.ndarray  # float64 (14,) safe action
    limits: frozenset[SafetyLimit]  # which limits acted this tick (empty: passed unchanged)

    @property
    def intervened(self) -> bool:
        """Whether the filter changed the action."""
        return bool(self.limits)


@dataclass
class SafetyCounters:
    """Per-episode counts of ticks on which each limit acted."""

    ticks: int = 0  # ticks filtered
    by_limit: Counter = field(default_factory=Counter)  # SafetyLimit -> ticks on which it acted

    @property
    def intervened_ticks(self) -> int:
        """Ticks on which at least one limit acted."""
        return self.by_limit.get("_any", 0)

    def as_dict(self) -> dict[str, int]:
        """``{limit: ticks}`` for every limit, plus ``ticks`` and ``intervened_ticks``."""
        out = {limit.value: int(self.by_limit.get(limit, 0)) for limit in SafetyLimit}
        out["ticks"] = self.ticks
        out["intervened_ticks"] = self.intervened_ticks
        return out


class SafetyFilter:
    """Makes every commanded action safe relative to the last commanded one.

    Call :meth:`reset` at the start of each episode with the robot's current action (its
    end-effector poses and gripper openings), then :meth:`filter` once per tick.
    """

    def __init__(self, config: SafetyConfig | None = None) -> None:
        self.config = config or SafetyConfig()
        self._low = np.asarray(self.config.workspace_low, dtype=np.float64)
        self._high = np.asarray(self.config.workspace_high, dtype=np.float64)
        self._last: np.ndarray | None = None
        self._last_rotations: list[SO3 | None] = [None] * len(ARMS)  # SO3 of _last's rotations, when known
        self._last_actor: Actor | None = None
        self.counters = SafetyCounters()

    @property
    def last_action(self) -> np.ndarray:
        """The last safe action sent (what the robot is commanded to hold)."""
        if self._last is None:
            raise Conflict("the safety filter has not been reset for an episode")
        return self._last.copy()

    def reset(self, current_action: np.ndarray) -> None:
        """Start an episode from the robot's current command; counters start from zero."""
        action = validate_action(current_action)  # the robot's own command: 14-D and finite
        self._last = self._clip_workspace(action.copy())[0]
        self._last_rotations = [None] * len(ARMS)
        self._last_actor = None
        self.counters = SafetyCounters()

    def filter(self, action: np.ndarray, actor: Actor) -> SafetyResult:
        """The safe version of ``action`` from ``actor`` for this tick."""
        if self._last is None:
            raise Conflict("the safety filter has not been reset for an episode")
        proposed = action_array(action)  # InvalidAction: not a 14-D vector (a bug in its source)
        limits: set[SafetyLimit] = set()
        handover = self._last_actor is not None and actor != self._last_actor
        self._last_actor = actor
        if not np.isfinite(proposed).all():
            return self._finish(self._last.copy(), {SafetyLimit.NON_FINITE})  # same values: rotations stay
        out = proposed.copy()
        rotations = [self._filter_arm(a, out, handover, limits) for a in range(len(ARMS))]
        result = self._finish(out, limits)
        self._last_rotations = rotations
        return result

    def _filter_arm(self, a: int, out: np.ndarray, handover: bool, limits: set[SafetyLimit]) -> SO3 | None:
        """Steps 2-5 for arm ``a``, in place on ``out``; the limits that acted go into ``limits``.

        Returns the rotation of the command written when it is ``SO3.exp`` of the rotation vector
        written (the proposed one passed), so the next tick need not recompute it; else ``None``.
        """
        cfg = self.config
        i = a * ARM_ACTION_DIM
        last_p, last_r = self._last[i : i + 3], self._last_rotation(a)
        p, r = out[i : i + 3].copy(), SO3.exp(out[i + 3 : i + 6])
        rotation_changed = handed_over = False
        if handover:
            gap_p = vector_norm(p - last_p)
            gap_r = (last_r.inverse() @ r).angle()
            if gap_p > cfg.handover_translation or gap_r > cfg.handover_rotation:
                limits.add(SafetyLimit.HANDOVER)
                p, r, rotation_changed, handed_over = last_p.copy(), last_r, True, True
        clipped = p.clip(self._low[a], self._high[a])  # = np.clip, without its dispatch
        if not (clipped == p).all():
            limits.add(SafetyLimit.WORKSPACE)
            p = clipped
        step = p - last_p
        dist = vector_norm(step)
        if dist > cfg.max_translation:
            limits.add(SafetyLimit.TRANSLATION_RATE)
            p = last_p + step * (cfg.max_translation / dist)
        turn = (last_r.inverse() @ r).angle()
        if turn > cfg.max_rotation:
            limits.add(SafetyLimit.ROTATION_RATE)
            r, rotation_changed = last_r.interpolate(r, cfg.max_rotation / turn), True
        out[i : i + 3] = p
        if rotation_changed:
            out[i + 3 : i + 6] = r.log()
        out[i + 6] = self._filter_gripper(float(out[i + 6]), float(self._last[i + 6]), handed_over, limits)
        return None if rotation_changed else r

    def _filter_gripper(self, g: float, last_g: float, handed_over: bool, limits: set[SafetyLimit]) -> float:
        """The gripper command after the hand-over, rate and range limits."""
        cfg = self.config
        if handed_over:
            g = last_g  # the whole arm command starts from the commanded one
        if abs(g - last_g) > cfg.max_gripper:
            limits.add(SafetyLimit.GRIPPER_RATE)
            g = last_g + float(np.sign(g - last_g)) * cfg.max_gripper
        if not 0.0 <= g <= 1.0:
            limits.add(SafetyLimit.GRIPPER_RANGE)
            g = min(max(g, 0.0), 1.0)
        return g

    def _last_rotation(self, a: int) -> SO3:
        """``SO3.exp`` of arm ``a``'s last commanded rotation vector (the same bits whether cached or not)."""
        cached = self._last_rotations[a]
        if cached is not None:
            return cached
        i = a * ARM_ACTION_DIM
        return SO3.exp(self._last[i + 3 : i + 6])

    def _finish(self, action: np.ndarray, limits: set[SafetyLimit]) -> SafetyResult:
        self._last = action
        self.counters.ticks += 1
        for limit in limits:
            self.counters.by_limit[limit] += 1
        if limits:
            self.counters.by_limit["_any"] += 1
        return SafetyResult(action.copy(), frozenset(limits))

    def _clip_workspace(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        clipped = False
        for a in range(len(ARMS)):
            i = a * ARM_ACTION_DIM
            p = np.clip(action[i : i + 3], self._low[a], self._high[a])
            clipped |= not np.array_equal(p, action[i : i + 3])
            action[i : i + 3] = p
            action[i + 6] = np.clip(action[i + 6], 0.0, 1.0)
        return action, clipped

