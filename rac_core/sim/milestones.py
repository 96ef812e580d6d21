"""Milestones of ``bimanual-assembly``: finer, named progress stages inside each sub-task.

Sub-task success stays the paper's binary measure (``rac_core.sim.task``); milestones show
learning before it shows there. ``MILESTONES`` lists them in task order; the last milestone of
each sub-task is that sub-task's success detector:

- ``insert_block``: ``socket_held`` (left gripper on the handle), ``socket_at_assembly`` (socket
  upright on the table at the assembly point), ``block_held`` (right gripper on the block, the
  socket at the assembly point), ``block_over_socket`` (held block centred over the socket),
  ``block_seated`` (block on the cavity floor), ``block_released`` (= sub-task 1 done);
- ``seat_cap``: ``cap_held``, ``cap_over_block`` (held cap centred over the block), ``cap_seated``
  (cap on the inserted block), ``cap_released`` (= sub-task 2 done);
- ``place_on_platform``: ``workpiece_lifted`` (assembled workpiece held off the table),
  ``workpiece_over_platform`` (held over the platform's top face), ``workpiece_on_platform``
  (standing on it), ``workpiece_released`` (= sub-task 3 done).

Each milestone is a pure function of the physics state built from the task's detectors and
constants. Only the milestones of the sub-task being attempted are looked at: with ``progress``
sub-tasks done, all milestones of those count as met, and a later sub-task's test (the right
gripper on the cap while the block is still out) does not count. Within a sub-task the furthest
milestone whose test holds counts, so a stage that both arms work on in parallel is folded into
the later test (``block_held`` asks for the socket at the assembly point too).

"Held" is the expert's own grasp test (``WorldView.in_gripper``: the part's grasp region between
the pads, the pads closed to about its width), evaluated on the physics through ``PhysicsView``,
and both pads touching the part.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from rac_core.backend import Backend, Observation
from rac_core.sim import scene, task
from rac_core.sim.expert import ASSEMBLY_XY, WorldView
from rac_core.sim.physics import Physics
from rac_core.sim.task import PLATFORM_TOP, SEAT_TOL_Z, SUBTASKS, subtask_success, upright, workpiece_assembled
from rac_core.station import EpisodeSpec, EpisodeSummary, Subscriber, TickRecord

ASSEMBLY_TOL_XY = 0.02  # socket centre within this of the expert's assembly point (m)
OVER_TOL_XY = 0.01  # a held part's centre within this of the axis of what it goes into (m)
LIFT_Z = 0.01  # the socket's base this far above the table counts as lifted (m)
CAP_HEIGHT = scene.CAP_HEIGHT  # pink cap, rim to top (m)
CAP_WIDTH = 2 * scene.OUTER_HALF  # pink cap's outer width (m)


class _Lazy(dict):
    """A dict that computes a missing entry from its key once."""

    def __init__(self, compute: Callable[[str], Any]) -> None:
        super().__init__()
        self._compute = compute

    def __missing__(self, key: str) -> Any:
        value = self[key] = self._compute(key)
        return value


class PhysicsView(WorldView):
    """The expert's ``WorldView`` (tool and object poses, pad opening) read from a ``Physics``.

    Same attributes and methods as a view parsed from an observation (``in_gripper``,
    ``handle``, ``yaw``), so the milestones use the expert's own grasp test, not a copy of it.
    Poses are read from the physics when first asked for, and detectors and contact queries run
    once, so the tests of one state share them; a view is of one state: make a new one after
    stepping.
    """

    def __init__(self, phys: Physics) -> None:  # no super().__init__: there is no observation
        self.phys = phys
        tcp = _Lazy(phys.tcp_pose)
        obj = _Lazy(phys.object_pose)
        self.tcp_pos = _Lazy(lambda arm: tcp[arm][0])
        self.tcp_rot = _Lazy(lambda arm: tcp[arm][1])
        self.opening = _Lazy(phys.gripper_opening)
        self.obj_pos = _Lazy(lambda name: obj[name][0])
        self.obj_rot = _Lazy(lambda name: obj[name][1])
        self._memo: dict[object, bool] = {}  # detector (or pad query) -> its result on this state

    def pads_touch(self, arm: str, name: str) -> bool:
        """Both pads of ``arm`` touch object ``name`` (``Physics.pads_touch_object``, once per view)."""
        key = ("pads", arm, name)
        if key not in self._memo:
            self._memo[key] = all(self.phys.pads_touch_object(arm, name))
        return self._memo[key]

    def once(self, detector: Callable[[Physics], bool]) -> bool:
        """``detector(phys)``, computed once per view."""
        if detector not in self._memo:
            self._memo[detector] = bool(detector(self.phys))
        return self._memo[detector]

    def shared(self, test: Callable[[PhysicsView], bool]) -> bool:
        """``test(view)`` of a test that several milestones ask for, computed once per view."""
        key = ("shared", test)
        if key not in self._memo:
            self._memo[key] = bool(test(self))
        return self._memo[key]


def _view(state: Physics | PhysicsView) -> PhysicsView:
    return state if isinstance(state, PhysicsView) else PhysicsView(state)


# --- geometric tests --------------------------------------------------------------------------
def _holds(view: PhysicsView, arm: str, name: str, centre: np.ndarray, width: float, half_length: float,
           half_height: float) -> bool:
    """``arm`` grips object ``name``: ``centre`` of its grasp region between the pads (anywhere
    within ``half_length`` along the pads and ``half_height`` up or down), the pads closed to about
    ``width`` and both touching it."""
    return view.in_gripper(arm, centre, width, tol_xy=half_length, tol_z=half_height) and view.pads_touch(arm, name)


def holds_socket(state: Physics | PhysicsView) -> bool:
    """The left gripper holds the blue socket by its handle."""
    view = _view(state)
    return _holds(view, "left", "blue_socket", view.handle(), 2 * scene.HANDLE_HALF[0], scene.HANDLE_HALF[1],
                  scene.HANDLE_HALF[2])


def holds_block(state: Physics | PhysicsView) -> bool:
    """The right gripper holds the white block (across any two opposite faces, anywhere up its sides)."""
    view = _view(state)
    return _holds(view, "right", "white_block", view.obj_pos["white_block"], 2 * scene.BLOCK_HALF[0],
                  scene.BLOCK_HALF[1], scene.BLOCK_HALF[2])


def holds_cap(state: Physics | PhysicsView) -> bool:
    """The right gripper holds the pink cap across its walls."""
    view = _view(state)
    centre = view.obj_pos["pink_cap"] + view.obj_rot["pink_cap"] @ np.array([0.0, 0.0, CAP_HEIGHT / 2])
    return _holds(view, "right", "pink_cap", centre, CAP_WIDTH, CAP_WIDTH / 2, CAP_HEIGHT / 2)


def held_together(state: Physics | PhysicsView) -> bool:
    """The block sits in the socket and the cap on the block, each seen in the frame of the part it
    sits in: the assembled workpiece, however tilted (a socket carried by its handle tilts)."""
    view = _view(state)
    return view.once(task.block_in_socket) and view.once(task.cap_seated)


def _axis_offset(view: PhysicsView, part: str, ref: str) -> float:
    """Horizontal distance (m) of ``part``'s origin from ``ref``'s vertical axis, in ``ref``'s frame."""
    rel = view.obj_rot[ref].T @ (view.obj_pos[part] - view.obj_pos[ref])
    return float(np.hypot(rel[0], rel[1]))


# --- the milestones: each takes a Physics (or a PhysicsView of one) -------------------------------
def socket_held(state: Physics | PhysicsView) -> bool:
    """``insert_block`` 1: the left gripper holds the socket by its handle."""
    return _view(state).shared(holds_socket)


def socket_at_assembly(state: Physics | PhysicsView) -> bool:
    """``insert_block`` 2: the socket stands upright on the table within ``ASSEMBLY_TOL_XY`` of the
    assembly point, where the right arm reaches it."""
    view = _view(state)
    p = view.obj_pos["blue_socket"]
    return bool(np.linalg.norm(p[:2] - ASSEMBLY_XY) < ASSEMBLY_TOL_XY and abs(p[2]) < SEAT_TOL_Z
                and upright(view.obj_rot["blue_socket"]))


def block_held(state: Physics | PhysicsView) -> bool:
    """``insert_block`` 3: the right gripper holds the white block while the socket stands at the
    assembly point (the arms work in parallel; this is where their work meets)."""
    view = _view(state)
    return view.shared(socket_at_assembly) and view.shared(holds_block)


def block_over_socket(state: Physics | PhysicsView) -> bool:
    """``insert_block`` 4: the held block is centred over (or in) the socket within ``OVER_TOL_XY``."""
    view = _view(state)
    return _axis_offset(view, "white_block", "blue_socket") < OVER_TOL_XY and view.shared(holds_block)


def block_seated(state: Physics | PhysicsView) -> bool:
    """``insert_block`` 5: the block stands on the floor of the socket's cavity (held or not)."""
    return _view(state).once(task.block_inserted)


def block_released(state: Physics | PhysicsView) -> bool:
    """``insert_block`` 6 = sub-task 1 done: the block is seated, at rest, the right arm off it."""
    view = _view(state)
    return block_seated(view) and subtask_success(view.phys, 0)


def cap_held(state: Physics | PhysicsView) -> bool:
    """``seat_cap`` 1: the right gripper holds the pink cap."""
    return _view(state).shared(holds_cap)


def cap_over_block(state: Physics | PhysicsView) -> bool:
    """``seat_cap`` 2: the held cap is centred over (or on) the block within ``OVER_TOL_XY``."""
    view = _view(state)
    return _axis_offset(view, "pink_cap", "white_block") < OVER_TOL_XY and view.shared(holds_cap)


def cap_seated(state: Physics | PhysicsView) -> bool:
    """``seat_cap`` 3: the cap sits on the block, the block in the socket (held or not)."""
    return _view(state).once(workpiece_assembled)


def cap_released(state: Physics | PhysicsView) -> bool:
    """``seat_cap`` 4 = sub-task 2 done: the cap is seated, at rest, the right arm off it."""
    view = _view(state)
    return cap_seated(view) and subtask_success(view.phys, 1)


def workpiece_lifted(state: Physics | PhysicsView) -> bool:
    """``place_on_platform`` 1: the left gripper holds the assembled workpiece, the socket's base
    more than ``LIFT_Z`` above the table."""
    view = _view(state)
    return (bool(view.obj_pos["blue_socket"][2] > LIFT_Z) and view.shared(held_together)
            and view.shared(holds_socket))


def workpiece_over_platform(state: Physics | PhysicsView) -> bool:
    """``place_on_platform`` 2: the held, assembled workpiece's base is within the platform's top
    face in x and y and not below it."""
    view = _view(state)
    return (bool(view.obj_pos["blue_socket"][2] > PLATFORM_TOP - SEAT_TOL_Z)
            and view.once(task.socket_over_platform) and view.shared(held_together) and view.shared(holds_socket))


def workpiece_on_platform(state: Physics | PhysicsView) -> bool:
    """``place_on_platform`` 3: the assembled workpiece stands on the platform (held or not)."""
    view = _view(state)
    return view.once(task.socket_on_platform) and cap_seated(view)


def workpiece_released(state: Physics | PhysicsView) -> bool:
    """``place_on_platform`` 4 = sub-task 3 done: on the platform, at rest, the left arm off it."""
    view = _view(state)
    return workpiece_on_platform(view) and subtask_success(view.phys, 2)


SUBTASK_MILESTONES: dict[str, tuple[tuple[str, Callable[[Physics | PhysicsView], bool]], ...]] = {
    "insert_block": (
        ("socket_held", socket_held),
        ("socket_at_assembly", socket_at_assembly),
        ("block_held", block_held),
        ("block_over_socket", block_over_socket),
        ("block_seated", block_seated),
        ("block_released", block_released),
    ),
    "seat_cap": (
        ("cap_held", cap_held),
        ("cap_over_block", cap_over_block),
        ("cap_seated", cap_seated),
        ("cap_released", cap_released),
    ),
    "place_on_platform": (
        ("workpiece_lifted", workpiece_lifted),
        ("workpiece_over_platform", workpiece_over_platform),
        ("workpiece_on_platform", workpiece_on_platform),
        ("workpiece_released", workpiece_released),
    ),
}
"""Sub-task name -> its milestones (name, test) in order; the last test is the sub-task's success."""

assert tuple(SUBTASK_MILESTONES) == SUBTASKS
MILESTONES: tuple[str, ...] = tuple(name for stages in SUBTASK_MILESTONES.values() for name, _ in stages)
"""Every milestone name in task order; a milestone's index here is what trials and episodes store."""
MILESTONE_TESTS: tuple[Callable[[Physics | PhysicsView], bool], ...] = tuple(
    test for stages in SUBTASK_MILESTONES.values() for _, test in stages
)
"""The test of each milestone, in ``MILESTONES`` order."""
MILESTONE_SUBTASK: tuple[int, ...] = tuple(k for k, stages in enumerate(SUBTASK_MILESTONES.values()) for _ in stages)
"""Index of the sub-task each milestone belongs to."""
_BOUNDS = tuple(  # (first, last) milestone index of each sub-task
    (MILESTONE_SUBTASK.index(k), len(MILESTONE_SUBTASK) - 1 - MILESTONE_SUBTASK[::-1].index(k))
    for k in range(len(SUBTASKS))
)


def _done_index(progress: int) -> int:
    """Index of the last milestone of the sub-tasks already done (-1 for none)."""
    return -1 if progress <= 0 else _BOUNDS[min(progress, len(SUBTASKS)) - 1][1]


def milestones_met(phys: Physics, progress: int) -> int:
    """Index in ``MILESTONES`` of the furthest milestone met now, -1 for none.

    The ``progress`` sub-tasks already done count as met whole; of the sub-task being attempted,
    the furthest milestone whose test holds in ``phys`` counts (its earlier tests need not hold
    any more: a seated block is no longer "held").
    """
    done = _done_index(progress)
    if progress >= len(SUBTASKS):
        return done
    first, last = _BOUNDS[max(progress, 0)]
    view = PhysicsView(phys)
    for k in range(last, first - 1, -1):
        if MILESTONE_TESTS[k](view):
            return k
    return done


def milestone_name(index: int | None) -> str | None:
    """The name of milestone ``index``; ``None`` for ``None`` or -1 (none reached)."""
    if index is None or index < 0:
        return None
    return MILESTONES[index]


class MilestoneTracker:
    """The furthest milestone one rollout reached: ``update`` it with the physics every tick.

    ``furthest`` is the largest ``milestones_met`` over every ``update`` since ``reset`` (-1 = none).
    An update only tests the milestones of the sub-task being attempted that lie past the furthest
    so far, from the sub-task's last down to the first that holds, on one shared view of the state:
    about a tenth of a millisecond on the sim (a control tick at 60 Hz has 16.7 ms), nothing once
    the sub-task's last milestone is reached. Every call evaluates, so the final state counts when
    it is the last update.
    """

    def __init__(self) -> None:
        self.furthest = -1

    def reset(self) -> None:
        """Start a new rollout (nothing reached)."""
        self.furthest = -1

    def update(self, phys: Physics, progress: int) -> int:
        """Take the state ``phys`` with ``progress`` sub-tasks done; returns ``furthest``."""
        self.furthest = max(self.furthest, _done_index(progress))
        if 0 <= progress < len(SUBTASKS):
            first, last = _BOUNDS[progress]
            view = PhysicsView(phys)
            for k in range(last, max(first, self.furthest + 1) - 1, -1):
                if MILESTONE_TESTS[k](view):
                    self.furthest = k
                    break
        return self.furthest

    @property
    def furthest_name(self) -> str | None:
        """Name of the furthest milestone reached, ``None`` while none is."""
        return milestone_name(self.furthest)


class MilestoneSubscriber(Subscriber):
    """A station subscriber that tracks each episode's furthest milestone on a simulated backend.

    On the loop thread, after each tick's action, it updates a ``MilestoneTracker`` with
    ``backend.physics`` and the progress the backend's task reports then; at the episode's end it
    updates once more with the summary's progress, so the final state is never missed.
    ``furthest`` is the current (or last) episode's furthest milestone index.
    """

    def __init__(self, backend: Backend) -> None:
        if not isinstance(getattr(backend, "physics", None), Physics):
            raise TypeError(f"{type(backend).__name__} has no simulator physics to track milestones on")
        self.backend = backend
        self.tracker = MilestoneTracker()

    @classmethod
    def for_backend(cls, backend: Backend | None) -> MilestoneSubscriber | None:
        """A subscriber for a simulated backend (one with ``.physics``); ``None`` for any other."""
        return cls(backend) if isinstance(getattr(backend, "physics", None), Physics) else None

    @property
    def furthest(self) -> int:
        """Furthest milestone index of the current (or last) episode, -1 for none."""
        return self.tracker.furthest

    def _update(self, progress: int | None = None) -> None:
        if progress is None:
            progress = self.backend.task_state().progress
        self.tracker.update(self.backend.physics, progress)  # type: ignore[attr-defined]

    def on_episode_start(self, spec: EpisodeSpec, first: Observation) -> None:
        self.tracker.reset()
        self._update()

    def on_step(self, record: TickRecord) -> None:
        self._update()

    def on_episode_end(self, summary: EpisodeSummary) -> None:
        self._update(summary.progress)
