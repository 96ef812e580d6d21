"""Sub-task success detectors and the irrecoverable-failure detector, from constructed states."""

from __future__ import annotations

import numpy as np
import pytest

from rac_core.sim import scene
from rac_core.sim.env import rotvec_to_mat
from rac_core.sim.ik import ArmIK
from rac_core.sim.physics import Physics, yaw_quat
from rac_core.sim.task import (
    PLATFORM_TOP,
    BimanualAssemblyTask,
    block_inserted,
    cap_seated,
    failure_reason,
    socket_on_platform,
    subtask_success,
)

BLOCK_Z_IN_SOCKET = scene.SOCKET_FLOOR + scene.BLOCK_HALF[2]  # block centre above the socket origin when inserted
CAP_Z_ON_BLOCK = scene.BLOCK_HALF[2] - scene.CAP_DEPTH  # cap origin above the block centre when seated


@pytest.fixture()
def phys() -> Physics:
    p = Physics()
    BimanualAssemblyTask().initialize_episode(p, np.random.default_rng(0))
    return p


def place(phys: Physics, socket=(0.42, 0.0, 0.0, 0.1), block=None, cap=None) -> None:
    """Socket at (x, y, z, yaw); block/cap relative to it as (dx, dy, dz, dyaw) in the socket frame."""
    sx, sy, sz, syaw = socket
    phys.set_object_pose("blue_socket", np.array([sx, sy, sz]), yaw_quat(syaw))
    rot = np.array([[np.cos(syaw), -np.sin(syaw), 0], [np.sin(syaw), np.cos(syaw), 0], [0, 0, 1]])
    if block is not None:
        dx, dy, dz, dyaw = block
        phys.set_object_pose("white_block", np.array([sx, sy, sz]) + rot @ [dx, dy, dz], yaw_quat(syaw + dyaw))
    if cap is not None:
        dx, dy, dz, dyaw = cap
        phys.set_object_pose("pink_cap", np.array([sx, sy, sz]) + rot @ [dx, dy, dz], yaw_quat(syaw + dyaw))
    phys.forward()


def inserted(dx=0.0, dy=0.0, dz=0.0, dyaw=0.0):
    return (dx, dy, BLOCK_Z_IN_SOCKET + dz, dyaw)


def seated(dx=0.0, dy=0.0, dz=0.0):
    return (dx, dy, BLOCK_Z_IN_SOCKET + CAP_Z_ON_BLOCK + dz, 0.0)


def test_initial_state_completes_nothing_and_has_not_failed(phys: Physics) -> None:
    for k in range(3):
        assert not subtask_success(phys, k)
    assert failure_reason(phys) is None


def test_insert_detector_accepts_the_block_in_the_socket(phys: Physics) -> None:
    place(phys, block=inserted(dx=0.002, dyaw=np.pi / 2))  # square block: a quarter turn is the same fit
    assert block_inserted(phys)
    assert subtask_success(phys, 0)


@pytest.mark.parametrize(
    "block",
    [inserted(dx=0.010), inserted(dy=-0.012), inserted(dz=0.02), (0.10, 0.0, scene.BLOCK_HALF[2], 0.0)],
    ids=["off-axis-x", "off-axis-y", "not-down", "beside-socket"],
)
def test_insert_detector_rejects_a_block_that_is_not_inserted(phys: Physics, block) -> None:
    place(phys, block=block)
    assert not block_inserted(phys)
    assert not subtask_success(phys, 0)


def test_insert_detector_rejects_a_tilted_block(phys: Physics) -> None:
    place(phys, block=inserted())
    a = phys.object_qpos["white_block"]
    tilt = np.array([np.cos(0.15), np.sin(0.15), 0.0, 0.0])  # 17 degrees about x
    phys.data.qpos[a + 3 : a + 7] = tilt
    phys.forward()
    assert not block_inserted(phys)


def test_insert_needs_the_block_at_rest(phys: Physics) -> None:
    place(phys, block=inserted())
    d = phys.object_dof["white_block"]
    phys.data.qvel[d : d + 3] = [0.0, 0.0, -0.3]
    assert block_inserted(phys)
    assert not subtask_success(phys, 0)


def test_insert_needs_the_gripper_released(phys: Physics) -> None:
    place(phys, block=inserted())
    # Right gripper closed on the block's top.
    ik = ArmIK("right")
    bp, _ = phys.object_pose("white_block")
    target = bp + np.array([0.0, 0.0, scene.BLOCK_HALF[2] - 0.014]) - scene.ARM_BASES["right"]
    q, ok = ik.solve(target, rotvec_to_mat(np.array([0.0, 0.0, 0.1])), ik.q_home, max_iters=200)
    assert ok
    phys.data.qpos[phys.arm_qpos["right"]] = q
    phys.data.qpos[phys.finger_qpos["right"]] = scene.BLOCK_HALF[0] - 0.0015
    phys.forward()
    assert phys.arm_touches_object("right", "white_block")
    assert block_inserted(phys)
    assert not subtask_success(phys, 0)


def test_cap_detector(phys: Physics) -> None:
    place(phys, block=inserted(), cap=seated(dx=0.003))
    assert cap_seated(phys)
    assert subtask_success(phys, 1)
    place(phys, block=inserted(), cap=seated(dz=0.02))
    assert not cap_seated(phys)
    place(phys, block=inserted(), cap=seated(dx=0.012))
    assert not cap_seated(phys)


def test_cap_on_a_block_outside_the_socket_is_not_sub_task_2(phys: Physics) -> None:
    # Block standing on the table beside the socket, cap seated on it.
    place(phys, block=(0.15, 0.0, scene.BLOCK_HALF[2], 0.0), cap=(0.15, 0.0, scene.BLOCK_HALF[2] + CAP_Z_ON_BLOCK, 0.0))
    assert cap_seated(phys)
    assert not subtask_success(phys, 1)


def test_platform_detector(phys: Physics) -> None:
    px, py = scene.PLATFORM_POS
    place(phys, socket=(px, py, PLATFORM_TOP, 0.2), block=inserted(), cap=seated())
    assert socket_on_platform(phys)
    assert subtask_success(phys, 2)
    # Hanging over the edge of the platform.
    place(phys, socket=(px + scene.PLATFORM_HALF[0], py, PLATFORM_TOP, 0.0), block=inserted(), cap=seated())
    assert not socket_on_platform(phys)
    # On the table next to the platform.
    place(phys, socket=(px, py - 0.2, 0.0, 0.0), block=inserted(), cap=seated())
    assert not socket_on_platform(phys)
    assert not subtask_success(phys, 2)


def test_progress_counts_sub_tasks_completed_in_order(phys: Physics) -> None:
    task = BimanualAssemblyTask()
    task.initialize_episode(phys, np.random.default_rng(1))
    px, py = scene.PLATFORM_POS
    # Cap seated on a block that is not in the socket: nothing counts.
    place(phys, block=(0.15, 0.0, scene.BLOCK_HALF[2], 0.0), cap=(0.15, 0.0, scene.BLOCK_HALF[2] + CAP_Z_ON_BLOCK, 0.0))
    task.update(phys, 1 / 60)
    assert task.state().progress == 0
    place(phys, block=inserted())
    task.update(phys, 1 / 60)
    assert task.state().progress == 1 and task.state().subtask == 1
    place(phys, socket=(px, py, PLATFORM_TOP, 0.0), block=inserted(), cap=seated())
    task.update(phys, 1 / 60)
    st = task.state()
    assert st.progress == 3 and st.success and not st.failed and st.done


@pytest.mark.parametrize(
    ("name", "pos", "reason"),
    [
        ("white_block", (0.35, 0.0, -0.30), "white_block fell off the table"),
        ("pink_cap", (1.20, 0.0, -0.70), "pink_cap fell off the table"),
        ("pink_cap", (0.86, 0.0, 0.0), "pink_cap is out of reach of both arms"),
        ("blue_socket", (0.60, -0.60, 0.0), "blue_socket is out of the left arm's reach"),
    ],
)
def test_failure_detector_names_what_failed(phys: Physics, name: str, pos, reason: str) -> None:
    phys.set_object_pose(name, np.array(pos), yaw_quat(0.0))
    phys.forward()
    assert failure_reason(phys) == reason
    task = BimanualAssemblyTask()
    task.update(phys, 1 / 60)
    st = task.state()
    assert st.failed and st.failure_reason == reason and st.done and not st.success


def _arms_into_each_other(phys: Physics) -> None:
    for arm in scene.ARMS:
        ik = ArmIK(arm)
        target = np.array([0.40, 0.0, 0.25]) - scene.ARM_BASES[arm]
        q, ok = ik.solve(target, rotvec_to_mat(np.zeros(3)), ik.q_home, max_iters=200)
        assert ok
        phys.data.qpos[phys.arm_qpos[arm]] = q
    phys.forward()


def test_collision_lock_is_a_failure_after_half_a_second(phys: Physics) -> None:
    _arms_into_each_other(phys)
    assert phys.arms_touching()
    task = BimanualAssemblyTask()
    for _ in range(20):  # 0.33 s
        task.update(phys, 1 / 60)
    assert not task.state().failed
    for _ in range(15):  # past 0.5 s
        task.update(phys, 1 / 60)
    st = task.state()
    assert st.failed and st.failure_reason.startswith("arms in a collision lock")


def test_brief_contact_between_arms_is_not_a_lock(phys: Physics) -> None:
    task = BimanualAssemblyTask()
    home = phys.data.qpos.copy()
    for _ in range(4):
        _arms_into_each_other(phys)
        for _ in range(20):
            task.update(phys, 1 / 60)
        phys.data.qpos[:] = home
        phys.forward()
        task.update(phys, 1 / 60)
    assert not task.state().failed


@pytest.mark.parametrize(
    ("offset", "turn", "fits"),
    [(0.0, 0.0, True), (0.0015, 0.0, True), (0.010, 0.0, True), (0.016, 0.0, False), (0.0, np.pi / 4, False)],
    ids=["centred", "in-the-clearance", "on-the-lead-in", "past-the-lead-in", "turned-45-degrees"],
)
def test_the_clearance_is_physical_an_offset_block_does_not_go_in(phys: Physics, offset: float, turn: float,
                                                                  fits: bool) -> None:
    """Drop the block 1 cm above the socket: within the 3 mm clearance, or landing on the rim's
    lead-in (up to about ``LEAD_IN_WIDTH`` + 3 mm off), it drops in; 16 mm off, or turned 45
    degrees (its diagonal wider than the cavity), it does not."""
    place(phys, block=(offset, 0.0, scene.SOCKET_FLOOR + scene.SOCKET_DEPTH + scene.BLOCK_HALF[2] + 0.01, turn))
    phys.step(1000)  # about 2 s
    assert block_inserted(phys) == fits
