"""SimBackend: the Backend contract, bad input, workspace clipping, reset randomisation and determinism."""

from __future__ import annotations

import re

import numpy as np
import pytest

from rac_core.backend import Backend, InvalidAction, NotConnected, UnknownCamera
from rac_core.errors import InvalidInput
from rac_core.sim import scene
from rac_core.sim.env import PRIVILEGED_NAMES, STATE_NAMES, SimBackend, SimConfig
from rac_core.sim.expert import ScriptedExpert


@pytest.fixture(scope="module")
def backend() -> SimBackend:
    b = SimBackend()
    b.connect()
    yield b
    b.close()


def test_backend_implements_the_interface(backend: SimBackend) -> None:
    assert isinstance(backend, Backend)
    assert backend.is_connected
    assert backend.control_hz == 60.0
    assert backend.camera_names == ()
    obs = backend.reset(0)
    assert obs.state.dtype == np.float32 and obs.state.shape == (len(STATE_NAMES),) == (39,)
    assert obs.privileged.dtype == np.float32 and obs.privileged.shape == (len(PRIVILEGED_NAMES),)
    assert obs.images == {} and obs.image_times == {}
    assert set(obs.to_dict()) == {"state", "privileged", "images"}
    assert backend.action_spec.shape == (14,)
    assert backend.action_spec.names[6] == "left.gripper" and backend.action_spec.names[13] == "right.gripper"
    st = backend.task_state()
    assert (st.subtask, st.progress, st.success, st.failed) == (0, 0, False, False)
    assert st.subtask_names == ("insert_block", "seat_cap", "place_on_platform")


def test_state_reports_the_tool_poses_and_their_distance(backend: SimBackend) -> None:
    obs = backend.reset(0)
    s = dict(zip(STATE_NAMES, obs.state.tolist()))
    # Home: both tools 0.376 m in front of their bases, 0.351 m up, pointing down (rotation vector 0).
    for arm in scene.ARMS:
        assert s[f"{arm}.ee_pos.x"] == pytest.approx(0.3756, abs=1e-3)
        assert s[f"{arm}.ee_pos.z"] == pytest.approx(0.3513, abs=1e-3)
        assert abs(s[f"{arm}.ee_rotvec.z"]) < 1e-6
        assert s[f"{arm}.gripper_opening"] == pytest.approx(2 * scene.FINGER_TRAVEL + 0.002, abs=1e-4)
    assert s["rel.distance"] == pytest.approx(0.8, abs=1e-3)
    assert s["rel.pos.y"] == pytest.approx(-0.8, abs=1e-3)


def test_privileged_state_carries_the_offsets_the_task_turns_on(backend: SimBackend) -> None:
    """The difference features equal the differences of the positions they come from."""
    obs = backend.reset(3)
    for _ in range(30):  # move the tools off home so tool offsets are not all alike
        backend.act(backend.current_action() + np.r_[0.002, 0, -0.002, 0, 0, 0, 0, 0, -0.002, 0, 0, 0, 0, 0])
    obs = backend.observe()
    s = dict(zip(STATE_NAMES, obs.state.tolist()))
    p = dict(zip(PRIVILEGED_NAMES, obs.privileged.tolist()))
    assert len(PRIVILEGED_NAMES) == 60

    def world(name: str) -> np.ndarray:
        return np.array([p[f"{name}.pos.{a}"] for a in "xyz"])

    for arm in scene.ARMS:
        tool = np.array([s[f"{arm}.ee_pos.{a}"] for a in "xyz"]) + scene.ARM_BASES[arm]
        for obj in ("white_block", "blue_socket", "pink_cap"):
            got = np.array([p[f"{obj}.from_{arm}_tool.{a}"] for a in "xyz"])
            np.testing.assert_allclose(got, world(obj) - tool, atol=1e-5)
    block_in_socket = np.array([p[f"white_block.from_blue_socket.{a}"] for a in "xyz"])
    np.testing.assert_allclose(block_in_socket, world("white_block") - world("blue_socket"), atol=1e-6)
    socket_on_platform = np.array([p[f"blue_socket.from_platform.{a}"] for a in "xyz"])
    np.testing.assert_allclose(socket_on_platform, world("blue_socket") - world("platform"), atol=1e-6)


@pytest.mark.parametrize(
    ("action", "expected"),
    [
        (np.zeros(13), "shape (14,)"),
        (np.zeros((2, 7)), "shape (14,)"),
        (np.r_[np.zeros(13), np.nan], "finite"),
        (np.r_[np.inf, np.zeros(13)], "finite"),
        (["a"] * 14, "numeric"),
    ],
    ids=["short", "2x7", "nan", "inf", "strings"],
)
def test_bad_actions_raise_a_typed_error_and_change_nothing(backend: SimBackend, action, expected: str) -> None:
    backend.reset(0)
    before = backend.get_state()
    with pytest.raises(InvalidAction, match=re.escape(expected)) as err:
        backend.act(action)
    assert isinstance(err.value, InvalidInput)
    np.testing.assert_array_equal(backend.get_state(), before)


def test_unknown_camera_names_the_known_ones(backend: SimBackend) -> None:
    with pytest.raises(UnknownCamera, match="overhead") as err:
        backend.camera_intrinsics("ceiling")
    assert isinstance(err.value, InvalidInput)
    with pytest.raises(UnknownCamera):
        backend.camera_extrinsics("ceiling")
    with pytest.raises(UnknownCamera):
        SimBackend(SimConfig(cameras=("overhead", "ceiling")))


def test_out_of_workspace_targets_are_clipped_and_reported(backend: SimBackend) -> None:
    backend.reset(0)
    action = backend.current_action()
    action[0:3] = [3.0, 0.0, -1.0]  # left: far in front and below the table
    action[13] = 1.7  # right gripper beyond "closed"
    applied = backend.act(action)
    assert applied.position_clipped == (True, False)
    assert applied.gripper_clipped == (False, True)
    assert applied.clipped
    a = applied.action
    assert a[2] >= backend.config.workspace.low[2]
    assert np.linalg.norm(a[0:3] - [0, 0, scene.XARM7_MDH[0][2]]) <= backend.config.workspace.reach + 1e-6
    assert a[13] == 1.0
    np.testing.assert_allclose(applied.requested[0:3], [3.0, 0.0, -1.0])
    # The simulator keeps running: the arm heads for the clipped target, nothing blows up.
    for _ in range(60):
        backend.act(action)
    obs = backend.observe()
    assert np.all(np.isfinite(obs.state))
    assert backend.physics.tcp_pose("left")[0][2] > -0.01


def test_in_workspace_action_is_applied_unchanged(backend: SimBackend) -> None:
    backend.reset(0)
    action = backend.current_action()
    action[0] += 0.05
    applied = backend.act(action)
    assert not applied.clipped
    np.testing.assert_allclose(applied.action, action.astype(np.float32))


def test_use_before_connect_is_refused() -> None:
    b = SimBackend()
    with pytest.raises(NotConnected):
        b.reset(0)
    with pytest.raises(NotConnected):
        b.act(np.zeros(14))


def test_reset_randomises_the_objects_from_the_seed(backend: SimBackend) -> None:
    poses = {}
    for seed in range(6):
        obs = backend.reset(seed)
        poses[seed] = obs.privileged.copy()
        rz = backend.config.randomization
        for name, nominal in (("blue_socket", rz.socket), ("white_block", rz.block), ("pink_cap", rz.cap)):
            p, _ = backend.physics.object_pose(name)
            assert abs(p[0] - nominal[0]) <= rz.xy_range + 1e-9
            assert abs(p[1] - nominal[1]) <= rz.xy_range + 1e-9
    assert len({p.tobytes() for p in poses.values()}) == 6
    np.testing.assert_array_equal(backend.reset(3).privileged, poses[3])


def test_socket_and_platform_are_out_of_the_right_arms_reach_and_the_cap_out_of_the_lefts(backend: SimBackend) -> None:
    """Both arms are needed: neither can do the task alone."""
    for seed in range(10):
        backend.reset(seed)
        sock, _ = backend.physics.object_pose("blue_socket")
        handle = sock + np.array([0.0, 0.07, 0.0])
        assert np.linalg.norm(handle[:2] - scene.ARM_BASES["right"][:2]) > scene.ARM_REACH
        plat = scene.PLATFORM_POS
        assert np.linalg.norm(plat - scene.ARM_BASES["right"][:2]) > scene.ARM_REACH
        cap, _ = backend.physics.object_pose("pink_cap")
        assert np.linalg.norm(cap[:2] - scene.ARM_BASES["left"][:2]) > scene.ARM_REACH


def _trajectory(seed: int, ticks: int, noise: float) -> tuple[np.ndarray, np.ndarray]:
    b = SimBackend()
    b.connect()
    obs = b.reset(seed)
    expert = ScriptedExpert(b, noise=noise, seed=seed)
    states, actions = [], []
    for _ in range(ticks):
        a = expert.act(obs)
        b.act(a)
        obs = b.observe()
        actions.append(a)
        states.append(np.concatenate([obs.state, obs.privileged]))
    b.close()
    return np.array(states), np.array(actions)


def test_same_seed_gives_the_same_trajectory_bit_for_bit() -> None:
    s1, a1 = _trajectory(7, 400, noise=1.0)
    s2, a2 = _trajectory(7, 400, noise=1.0)
    assert s1.tobytes() == s2.tobytes()
    assert a1.tobytes() == a2.tobytes()
    s3, _ = _trajectory(8, 400, noise=1.0)
    assert s1.tobytes() != s3.tobytes()


def test_snapshot_restores_the_simulation_exactly(backend: SimBackend) -> None:
    obs = backend.reset(2)
    expert = ScriptedExpert(backend, seed=2)
    for _ in range(150):
        backend.act(expert.act(obs))
        obs = backend.observe()
    snap = backend.get_state()
    actions = [expert.act(backend.observe()) for _ in range(1)] * 30
    for a in actions:
        backend.act(a)
    after = backend.observe().state.copy()
    backend.set_state(snap)
    for a in actions:
        backend.act(a)
    np.testing.assert_array_equal(backend.observe().state, after)


def test_a_fork_runs_ahead_and_leaves_the_episode_as_it_was(backend: SimBackend) -> None:
    # the same expert episode twice: once straight, once with a second expert grasping ahead in a
    # fork at tick 120 (the dagger oracle's use); the episode after the fork is the straight one
    def episode(fork_at: int) -> tuple[np.ndarray, float]:
        obs = backend.reset(5)
        expert = ScriptedExpert(backend, noise=1.0, seed=9)
        states, ahead_moved = [], 0.0
        for t in range(300):
            backend.act(expert.act(obs))
            obs = backend.observe()
            if t == fork_at:
                before = (backend.ticks, backend.task_state(), backend.current_action().copy())
                with backend.fork():
                    other = ScriptedExpert(backend)
                    ahead = backend.observe(images=False)
                    other.take_over(ahead)
                    for _ in range(60):
                        backend.act(other.act(ahead))
                        ahead = backend.observe(images=False)
                    ahead_moved = float(np.abs(ahead.state - obs.state).max())
                assert (backend.ticks, backend.task_state()) == before[:2]
                np.testing.assert_array_equal(backend.current_action(), before[2])
            states.append(np.concatenate([obs.state, obs.privileged]))
        return np.array(states), ahead_moved

    straight, _ = episode(fork_at=-1)
    forked, moved = episode(fork_at=120)
    assert moved > 0.01  # the fork did run ahead (a second of motion)
    np.testing.assert_array_equal(forked, straight)


def test_other_control_rates_run_the_same_physics_time_per_tick() -> None:
    b = SimBackend(SimConfig(control_hz=30.0))
    b.connect()
    b.reset(0)
    for _ in range(30):
        b.act(b.current_action())
    assert b.observe().t_sim == pytest.approx(1.0, abs=1e-9)
    assert b.substeps * b.physics.model.opt.timestep == pytest.approx(1 / 30)
    b.close()


def test_gripper_sites_and_projection(backend: SimBackend) -> None:
    backend.reset(0)
    sites = backend.gripper_sites()
    assert sites.shape == (2, 3)
    np.testing.assert_allclose(sites[0], backend.physics.tcp_pose("left")[0])
    uv = backend.project(sites, "overhead")
    k = backend.camera_intrinsics("overhead")
    assert k.width == 224 and k.height == 224
    assert np.all((uv >= 0) & (uv < 224))
    # The left arm appears on the left of the overhead image.
    assert uv[0, 0] < uv[1, 0]
    t = backend.camera_extrinsics("overhead")
    np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-12)


def test_wild_but_finite_orientations_do_not_break_the_simulator(backend: SimBackend) -> None:
    backend.reset(0)
    action = backend.current_action()
    action[3:6] = [1e6, -3e5, 42.0]  # rotation vectors wrap around; nothing to clip
    action[10:13] = [np.pi, 0.0, 0.0]  # right tool pointing straight up
    for _ in range(120):
        backend.act(action)
    obs = backend.observe()
    assert np.all(np.isfinite(obs.state)) and np.all(np.isfinite(obs.privileged))
    assert not backend.task_state().failed


def test_wrist_camera_extrinsics_follow_the_arm(backend: SimBackend) -> None:
    backend.reset(0)
    before = backend.camera_extrinsics("left_wrist")
    fixed = backend.camera_extrinsics("overhead")
    action = backend.current_action()
    action[0] += 0.1
    for _ in range(60):
        backend.act(action)
    assert np.abs(backend.camera_extrinsics("left_wrist") - before).max() > 0.05
    np.testing.assert_array_equal(backend.camera_extrinsics("overhead"), fixed)
    # The left tool centre point is in front of the left wrist camera.
    p = backend.gripper_sites()[0]
    t = backend.camera_extrinsics("left_wrist")
    assert (t[:3, :3] @ p + t[:3, 3])[2] > 0.05
