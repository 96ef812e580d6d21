"""The arms' kinematics: Pinocchio and MuJoCo agree, IK reaches random reachable targets, the servos track."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from rac_core.sim import scene
from rac_core.sim.env import SimBackend, mat_to_rotvec, rotvec_to_mat
from rac_core.sim.ik import ArmIK
from rac_core.sim.physics import Physics


@pytest.fixture(scope="module")
def physics() -> Physics:
    return Physics()


@pytest.mark.parametrize("arm", scene.ARMS)
def test_pinocchio_model_matches_mujoco_forward_kinematics(physics: Physics, arm: str) -> None:
    ik = ArmIK(arm)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(ik.lower, ik.upper)
        physics.data.qpos[physics.arm_qpos[arm]] = q
        mujoco.mj_kinematics(physics.model, physics.data)
        p_mj, r_mj = physics.tcp_pose_base(arm)
        p_pin, r_pin = ik.fk(q)
        np.testing.assert_allclose(p_pin, p_mj, atol=1e-9)
        np.testing.assert_allclose(r_pin, r_mj, atol=1e-9)


def test_mdh_table_forward_kinematics_matches_pinocchio() -> None:
    ik = ArmIK("right")
    rng = np.random.default_rng(8)
    for _ in range(10):
        q = rng.uniform(-2.0, 2.0, 7)
        p, r = scene.tcp_forward_kinematics(q)
        p_pin, r_pin = ik.fk(q)
        np.testing.assert_allclose(p, p_pin, atol=1e-12)
        np.testing.assert_allclose(r, r_pin, atol=1e-12)
    # The home posture points the tool straight down.
    _, r_home = scene.tcp_forward_kinematics(scene.HOME_Q)
    np.testing.assert_allclose(r_home @ [0, 0, 1], [0, 0, -1], atol=1e-6)


def test_joint_limits_are_the_xarm7_datasheet_figures(physics: Physics) -> None:
    m = physics.model
    expected_deg = [(-360, 360), (-118, 120), (-360, 360), (-11, 225), (-360, 360), (-97, 180), (-360, 360)]
    for arm in scene.ARMS:
        for j, (lo, hi) in enumerate(expected_deg):
            rng = m.jnt_range[m.joint(f"{arm}_joint{j + 1}").id]
            assert math.degrees(rng[0]) == pytest.approx(lo, abs=0.1)
            assert math.degrees(rng[1]) == pytest.approx(hi, abs=0.1)
    # Both arms have 7 actuated joints and two fingers.
    assert m.nu == 2 * (7 + 2)


@pytest.mark.parametrize("arm", scene.ARMS)
def test_ik_reaches_random_reachable_targets_within_2mm_and_1deg(arm: str) -> None:
    ik = ArmIK(arm)
    rng = np.random.default_rng(11 if arm == "left" else 12)
    worst_pos, worst_rot = 0.0, 0.0
    for _ in range(60):
        # Reachable by construction: the pose of a random joint configuration around the work posture.
        q_true = np.clip(ik.q_home + rng.uniform(-0.9, 0.9, 7), ik.lower, ik.upper)
        target_p, target_r = ik.fk(q_true)
        q, converged = ik.solve(target_p, target_r, ik.q_home, max_iters=200)
        e_pos, e_rot = ik.pose_error(q, target_p, target_r)
        assert converged, (q_true, e_pos, e_rot)
        assert np.all(q >= ik.lower - 1e-12) and np.all(q <= ik.upper + 1e-12)
        worst_pos, worst_rot = max(worst_pos, e_pos), max(worst_rot, e_rot)
    assert worst_pos < 0.002
    assert worst_rot < math.radians(1.0)


def test_ik_keeps_joint_limits_for_unreachable_targets() -> None:
    ik = ArmIK("left")
    q, converged = ik.solve(np.array([2.0, 0.0, 0.3]), np.eye(3), ik.q_home, max_iters=50)
    assert not converged
    assert np.all(q >= ik.lower) and np.all(q <= ik.upper)


def test_simulated_arm_settles_on_end_effector_targets() -> None:
    """Closed loop: IK + joint servos + physics bring the tool within 2 mm and 1 degree of the target."""
    backend = SimBackend()
    backend.connect()
    backend.reset(0)
    rng = np.random.default_rng(5)
    for _ in range(3):
        action = backend.current_action()
        for i in range(2):
            s = 7 * i
            action[s : s + 3] += rng.uniform([-0.08, -0.1, -0.15], [0.1, 0.1, 0.05])
            action[s + 3 : s + 6] = rng.uniform(-0.3, 0.3, 3)
        for _ in range(90):
            applied = backend.act(action)
        assert not applied.clipped
        for i, arm in enumerate(scene.ARMS):
            s = 7 * i
            p, r = backend.physics.tcp_pose_base(arm)
            assert np.linalg.norm(p - action[s : s + 3]) < 0.002
            err = pin.log3(rotvec_to_mat(action[s + 3 : s + 6]) @ r.T)
            assert np.linalg.norm(err) < math.radians(1.0)
    backend.close()


def test_rotation_vector_convention_round_trips() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        r = rng.uniform(-1.5, 1.5, 3)
        np.testing.assert_allclose(mat_to_rotvec(rotvec_to_mat(r)), r, atol=1e-9)
    # Zero means "tool pointing straight down".
    np.testing.assert_allclose(rotvec_to_mat(np.zeros(3)) @ [0, 0, 1], [0, 0, -1], atol=1e-12)
