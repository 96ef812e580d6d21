"""Milestones of bimanual-assembly: from constructed states, and along scripted expert episodes."""

from __future__ import annotations

import numpy as np
import pytest

from rac_core.sim import scene
from rac_core.sim.env import SimBackend, rotvec_to_mat
from rac_core.sim.expert import ASSEMBLY_XY, run_episode
from rac_core.sim.ik import ArmIK
from rac_core.sim.milestones import (
    MILESTONE_SUBTASK,
    MILESTONE_TESTS,
    MILESTONES,
    SUBTASK_MILESTONES,
    MilestoneSubscriber,
    MilestoneTracker,
    PhysicsView,
    holds_block,
    milestone_name,
    milestones_met,
)
from rac_core.sim.physics import Physics
from rac_core.sim.task import PLATFORM_TOP, SUBTASKS, BimanualAssemblyTask
from tests.rac_core.sim.test_sim_task import inserted, place, seated

M = {name: k for k, name in enumerate(MILESTONES)}
LAST = [max(k for k, s in enumerate(MILESTONE_SUBTASK) if s == j) for j in range(len(SUBTASKS))]  # per sub-task
AT_ASSEMBLY = (float(ASSEMBLY_XY[0]), float(ASSEMBLY_XY[1]), 0.0, 0.05)


@pytest.fixture()
def phys() -> Physics:
    p = Physics()
    BimanualAssemblyTask().initialize_episode(p, np.random.default_rng(0))
    return p


def _close_right_gripper_on_block(phys: Physics) -> None:
    """The right tool at the block's upper part, the pads squeezing it (slightly into its faces)."""
    ik = ArmIK("right")
    bp, rb = phys.object_pose("white_block")
    target = bp + np.array([0.0, 0.0, scene.BLOCK_HALF[2] - 0.014]) - scene.ARM_BASES["right"]
    yaw = float(np.arctan2(rb[1, 0], rb[0, 0]))
    q, ok = ik.solve(target, rotvec_to_mat(np.array([0.0, 0.0, yaw])), ik.q_home, max_iters=200)
    assert ok
    phys.data.qpos[phys.arm_qpos["right"]] = q
    phys.data.qpos[phys.finger_qpos["right"]] = scene.BLOCK_HALF[0] - 0.0015
    phys.forward()


def test_names_cover_the_three_sub_tasks_in_order() -> None:
    assert tuple(SUBTASK_MILESTONES) == SUBTASKS
    assert MILESTONES == (
        "socket_held", "socket_at_assembly", "block_held", "block_over_socket", "block_seated", "block_released",
        "cap_held", "cap_over_block", "cap_seated", "cap_released",
        "workpiece_lifted", "workpiece_over_platform", "workpiece_on_platform", "workpiece_released",
    )
    assert len(MILESTONE_TESTS) == len(MILESTONES) == len(MILESTONE_SUBTASK)
    assert list(MILESTONE_SUBTASK) == sorted(MILESTONE_SUBTASK)
    assert [MILESTONES[k] for k in LAST] == ["block_released", "cap_released", "workpiece_released"]
    assert milestone_name(-1) is None and milestone_name(None) is None and milestone_name(0) == "socket_held"


def test_the_initial_state_meets_no_milestone(phys: Physics) -> None:
    assert milestones_met(phys, 0) == -1
    assert not any(test(phys) for test in MILESTONE_TESTS)


def test_done_sub_tasks_count_whole_whatever_the_state(phys: Physics) -> None:
    assert milestones_met(phys, 1) == M["block_released"]
    assert milestones_met(phys, 2) == M["cap_released"]
    assert milestones_met(phys, 3) == M["workpiece_released"]


def test_socket_at_the_assembly_point(phys: Physics) -> None:
    place(phys, socket=AT_ASSEMBLY)
    assert milestones_met(phys, 0) == M["socket_at_assembly"]
    place(phys, socket=(AT_ASSEMBLY[0] + 0.03, AT_ASSEMBLY[1], 0.0, 0.05))  # 3 cm off
    assert milestones_met(phys, 0) == -1
    place(phys, socket=(AT_ASSEMBLY[0], AT_ASSEMBLY[1], 0.05, 0.05))  # in the air
    assert milestones_met(phys, 0) == -1


def test_a_block_held_in_the_socket_is_seated_not_released(phys: Physics) -> None:
    place(phys, socket=AT_ASSEMBLY, block=inserted())
    _close_right_gripper_on_block(phys)
    assert holds_block(phys)
    assert all(MILESTONE_TESTS[M[n]](phys) for n in ("socket_at_assembly", "block_held", "block_over_socket",
                                                         "block_seated"))
    assert milestones_met(phys, 0) == M["block_seated"]
    # Let go: the same block, at rest and untouched, is sub-task 1 done.
    phys.reset_home()
    place(phys, socket=AT_ASSEMBLY, block=inserted())
    assert not holds_block(phys)
    assert milestones_met(phys, 0) == M["block_released"]


def test_a_block_held_beside_the_socket_is_held_not_over_it(phys: Physics) -> None:
    place(phys, socket=AT_ASSEMBLY, block=(0.0, -0.12, scene.BLOCK_HALF[2], 0.3))
    _close_right_gripper_on_block(phys)
    assert milestones_met(phys, 0) == M["block_held"]
    # The same grasp with the socket left where it started (not at the assembly point): only a grasp.
    place(phys, socket=(0.38, 0.24, 0.0, 0.0))
    assert holds_block(phys)
    assert milestones_met(phys, 0) == -1


def test_a_later_sub_task_is_not_looked_at_before_its_turn(phys: Physics) -> None:
    px, py = scene.PLATFORM_POS
    place(phys, socket=(px, py, PLATFORM_TOP, 0.0), block=inserted(), cap=seated())
    # Everything is on the platform, but with no sub-task done only sub-task 1's milestones count.
    assert milestones_met(phys, 0) == M["block_released"]
    assert milestones_met(phys, 1) == M["cap_released"]
    assert milestones_met(phys, 2) == M["workpiece_released"]


def test_cap_seated_and_workpiece_on_platform(phys: Physics) -> None:
    place(phys, socket=AT_ASSEMBLY, block=inserted(), cap=seated(dx=0.002))
    assert milestones_met(phys, 1) == M["cap_released"]
    assert milestones_met(phys, 2) == M["cap_released"]  # not lifted, not on the platform
    place(phys, socket=AT_ASSEMBLY, block=inserted(), cap=seated(dz=0.02))  # resting on the block's edge
    assert milestones_met(phys, 1) == M["block_released"]
    px, py = scene.PLATFORM_POS
    place(phys, socket=(px, py, PLATFORM_TOP, 0.1), block=inserted(), cap=seated())
    d = phys.object_dof["blue_socket"]
    phys.data.qvel[d : d + 3] = [0.0, 0.0, -0.2]  # still moving: on the platform, not yet let go
    assert milestones_met(phys, 2) == M["workpiece_on_platform"]


def test_tracker_keeps_the_furthest_and_takes_progress() -> None:
    phys = Physics()
    BimanualAssemblyTask().initialize_episode(phys, np.random.default_rng(0))
    tracker = MilestoneTracker()
    assert tracker.furthest == -1 and tracker.furthest_name is None
    place(phys, socket=AT_ASSEMBLY)
    assert tracker.update(phys, 0) == M["socket_at_assembly"]
    place(phys, socket=(0.38, 0.24, 0.0, 0.0))  # moved away again: the furthest stays
    assert tracker.update(phys, 0) == M["socket_at_assembly"]
    assert tracker.update(phys, 2) == M["cap_released"] and tracker.furthest_name == "cap_released"
    tracker.reset()
    assert tracker.furthest == -1 and tracker.furthest_name is None


@pytest.fixture(scope="module")
def expert_run():
    """Seed 0 without noise: per tick the progress, milestones_met, and the tracker's furthest."""
    backend = SimBackend()
    backend.connect()
    tracker = MilestoneTracker()
    subscriber = MilestoneSubscriber(backend)
    rows = []
    first_true: dict[int, int] = {}

    def on_step(t, obs, action, ts, expert):
        met = milestones_met(backend.physics, ts.progress)
        view = PhysicsView(backend.physics)
        for k, test in enumerate(MILESTONE_TESTS):  # each test on its own, once its sub-task's turn came
            if k not in first_true and MILESTONE_SUBTASK[k] <= ts.progress and test(view):
                first_true[k] = t
        subscriber.on_step(None)
        rows.append((ts.progress, met, tracker.update(backend.physics, ts.progress), subscriber.furthest))

    try:
        tracker.reset()
        backend.reset(0)
        subscriber.on_episode_start(None, None)
        result = run_episode(backend, 0, on_step=on_step)
        yield result, np.array(rows), first_true, tracker
    finally:
        backend.close()


def test_the_expert_reaches_every_milestone_in_order(expert_run) -> None:
    result, rows, first_true, tracker = expert_run
    assert result.success
    assert tracker.furthest == len(MILESTONES) - 1 and tracker.furthest_name == "workpiece_released"
    # every milestone's own test held at some tick of its sub-task, and they first held in order
    assert sorted(first_true) == list(range(len(MILESTONES)))
    ticks = [first_true[k] for k in range(len(MILESTONES))]
    assert ticks == sorted(ticks), dict(zip(MILESTONES, ticks, strict=True))


def test_the_tracker_is_the_running_max_and_meets_each_sub_task_end(expert_run) -> None:
    result, rows, first_true, _ = expert_run
    progress, met, furthest, subscribed = rows.T
    assert np.array_equal(furthest, np.maximum.accumulate(met))
    assert np.array_equal(subscribed, furthest)  # the station subscriber sees the same
    assert len(result.subtask_ticks) == len(SUBTASKS)
    for j, tick in enumerate(result.subtask_ticks):  # sub-task j completed in the act of row tick - 1
        assert progress[tick - 1] == j + 1 and progress[tick - 2] == j
        assert furthest[tick - 2] < LAST[j] <= furthest[tick - 1]
        assert first_true[LAST[j]] == tick - 1  # its last milestone is the task's own success detector
