"""Scripted expert: full episodes, "correct from here" after a disturbance (parts fallen over or held
tilted included), and "recover" to the start region."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from rac_core.operators import OperatorConfig
from rac_core.safety import SafetyConfig, SafetyFilter
from rac_core.sim import scene
from rac_core.sim.env import SimBackend, mat_to_rotvec
from rac_core.sim.expert import ScriptedExpert, run_episode
from rac_core.sim.physics import mat_to_quat
from rac_core.vocabulary import Actor


@pytest.fixture(scope="module")
def backend() -> SimBackend:
    b = SimBackend()
    b.connect()
    yield b
    b.close()


@pytest.mark.parametrize(("seed", "noise"), [(0, 0.0), (1, 1.0)])
def test_expert_completes_all_three_sub_tasks(backend: SimBackend, seed: int, noise: float) -> None:
    result = run_episode(backend, seed, noise=noise)
    assert result.success, result
    assert result.progress == 3
    assert len(result.subtask_ticks) == 3
    assert result.subtask_ticks[0] < result.subtask_ticks[1] < result.subtask_ticks[2] == result.ticks
    assert result.seconds < 40.0
    # The workpiece ends on the platform, assembled.
    p, _ = backend.physics.object_pose("blue_socket")
    assert np.linalg.norm(p[:2] - scene.PLATFORM_POS) < 0.03


def test_noise_makes_demonstrations_differ(backend: SimBackend) -> None:
    def actions(noise_seed: int) -> np.ndarray:
        obs = backend.reset(5)
        expert = ScriptedExpert(backend, noise=1.0, seed=noise_seed)
        out = []
        for _ in range(120):
            a = expert.act(obs)
            backend.act(a)
            obs = backend.observe()
            out.append(a)
        return np.array(out)

    a, b = actions(1), actions(2)
    assert np.abs(a - b).max() > 1e-3


def _run_until(backend, expert, pred, limit: int, recover: bool = False) -> int:
    obs = backend.observe()
    for t in range(limit):
        if pred():
            return t
        a = expert.recover_action(obs) if recover else expert.act(obs)
        backend.act(a)
        obs = backend.observe()
    return limit


def test_correct_from_here_after_a_disturbance_finishes_the_sub_task(backend: SimBackend) -> None:
    obs = backend.reset(3)
    expert = ScriptedExpert(backend, seed=3)
    # Let the expert get the block in hand, then a "policy" drags the right arm off to the side.
    _run_until(backend, expert, lambda: expert.steps["right"].startswith(("wait", "align")), 600)
    assert backend.task_state().progress == 0
    push = backend.current_action()
    push[7:10] += [-0.10, -0.12, 0.05]
    for _ in range(60):
        backend.act(push)
    expert.correct_from_here()
    t = _run_until(backend, expert, lambda: backend.task_state().progress >= 1, 1500)
    assert backend.task_state().progress >= 1, expert.steps
    assert not backend.task_state().failed
    assert t < 1500


def test_a_take_over_of_a_tilted_tool_commands_it_tool_down_and_finishes_the_sub_task(
    backend: SimBackend,
) -> None:
    # A "policy" tilts the right tool while it holds the block; the expert taking over from there
    # commands the tool down, as in every demonstration, instead of keeping the tilt it observes
    # (labels that copy the tool's tilt teach a policy to copy its own).
    obs = backend.reset(3)
    expert = ScriptedExpert(backend, seed=3)
    _run_until(backend, expert, lambda: expert.steps["right"].startswith(("wait", "align")), 600)
    tilt = backend.current_action()
    tilt[10:12] += [0.06, -0.04]  # the right tool's rotation vector, x and y
    for _ in range(45):
        backend.act(tilt)
    obs = backend.observe()
    observed = float(np.linalg.norm(mat_to_rotvec(backend.physics.tcp_pose_base("right")[1])[:2]))
    assert observed > 0.03
    expert.take_over(obs)
    commanded = []
    for _ in range(32):
        a = expert.act(obs)
        commanded.append(np.abs(a[[3, 4, 10, 11]]).max())
        backend.act(a)
        obs = backend.observe()
    assert max(commanded) < 1e-9, commanded[:4]
    t = _run_until(backend, expert, lambda: backend.task_state().progress >= 1, 1500)
    assert backend.task_state().progress >= 1 and not backend.task_state().failed, expert.steps
    assert t < 1500


def test_correct_from_here_regrasps_a_dropped_block(backend: SimBackend) -> None:
    obs = backend.reset(4)
    expert = ScriptedExpert(backend, seed=4)
    _run_until(backend, expert, lambda: expert.steps["right"].startswith(("wait", "align")), 600)
    # Open the right gripper in mid-air: the block falls back onto the table.
    drop = backend.current_action()
    drop[13] = 0.0
    for _ in range(60):
        backend.act(drop)
    bp, _ = backend.physics.object_pose("white_block")
    assert bp[2] < 0.06
    expert.correct_from_here()
    _run_until(backend, expert, lambda: backend.task_state().progress >= 1, 2000)
    assert backend.task_state().progress >= 1, expert.steps


def test_recover_returns_to_the_start_region_of_the_current_sub_task(backend: SimBackend) -> None:
    obs = backend.reset(6)
    expert = ScriptedExpert(backend, seed=6)
    assert expert.in_start_region(0, obs)
    # Disturb: both arms away from home and low.
    a = backend.current_action()
    a[0:3] += [0.1, -0.15, -0.2]
    a[7:10] += [0.05, 0.2, -0.25]
    for _ in range(90):
        backend.act(a)
    assert not expert.in_start_region(0, backend.observe())
    expert.correct_from_here()
    t = _run_until(backend, expert, lambda: expert.in_start_region(0, backend.observe()), 600, recover=True)
    assert t < 600
    assert expert.in_start_region(0, backend.observe())
    # From the start region the expert still completes the sub-task.
    expert.correct_from_here()
    _run_until(backend, expert, lambda: backend.task_state().progress >= 1, 1500)
    assert backend.task_state().progress >= 1


def test_recover_in_sub_task_2_keeps_the_socket_held(backend: SimBackend) -> None:
    obs = backend.reset(2)
    expert = ScriptedExpert(backend, seed=2)
    _run_until(backend, expert, lambda: backend.task_state().progress >= 1, 1500)
    assert backend.task_state().subtask == 1
    # Right arm pushed off towards the middle, low.
    a = backend.current_action()
    a[7:10] = [0.30, 0.25, 0.12]
    for _ in range(60):
        backend.act(a)
    obs = backend.observe()
    assert not expert.in_start_region(1, obs)
    expert.correct_from_here()
    _run_until(backend, expert, lambda: expert.in_start_region(1, backend.observe()), 600, recover=True)
    assert expert.in_start_region(1, backend.observe())
    assert backend.task_state().progress == 1 and not backend.task_state().failed
    sock, _ = backend.physics.object_pose("blue_socket")
    assert sock[2] < 0.005  # still standing where the left arm holds it


def _turn_over(backend: SimBackend, name: str, rotvec, height: float) -> None:
    """Put ``name`` back down where it stands, turned by ``rotvec`` (world frame), resting ``height`` up."""
    pos, rot = backend.physics.object_pose(name)
    backend.physics.set_object_pose(name, np.array([pos[0], pos[1], height]),
                                    mat_to_quat(pin.exp3(np.asarray(rotvec, dtype=float)) @ rot))
    backend.physics.forward()


def _tilt_deg(backend: SimBackend, name: str) -> float:
    return float(np.degrees(np.arccos(np.clip(backend.physics.object_pose(name)[1][2, 2], -1.0, 1.0))))


@pytest.mark.parametrize("rotvec", [(np.pi / 2, 0.0, 0.0), (0.0, -np.pi / 2, 0.0), (np.pi, 0.0, 0.0)],
                         ids=["on-its-side", "on-its-other-side", "upside-down"])
def test_correct_from_here_stands_a_fallen_block_up_and_inserts_it(backend: SimBackend, rotvec) -> None:
    # A block the policy knocked over cannot be grasped from above and lowered in: the expert picks
    # it up across its axis, turns it upright on the table (twice when upside down) and inserts it.
    backend.reset(0)
    _turn_over(backend, "white_block", rotvec, scene.BLOCK_HALF[0] if rotvec[0] != np.pi else scene.BLOCK_HALF[2])
    assert _tilt_deg(backend, "white_block") > 80
    expert = ScriptedExpert(backend, seed=1)
    t = _run_until(backend, expert, lambda: backend.task_state().progress >= 1, 1800)  # 30 s
    assert backend.task_state().progress >= 1, expert.steps
    assert not backend.task_state().failed
    assert t < 25 * 60  # within the scripted operator's correction limit (OperatorConfig.correct_timeout_s)


@pytest.mark.parametrize("rotvec", [(np.pi, 0.0, 0.0), (np.pi / 2, 0.0, 0.0)], ids=["upside-down", "on-its-side"])
def test_correct_from_here_turns_a_fallen_cap_over_and_seats_it(backend: SimBackend, rotvec) -> None:
    backend.reset(0)
    expert = ScriptedExpert(backend, seed=1)
    _run_until(backend, expert, lambda: backend.task_state().progress >= 1, 1500)
    assert backend.task_state().progress == 1
    _run_until(backend, expert, lambda: expert.steps["right"].startswith("approach_cap"), 300)
    _turn_over(backend, "pink_cap", rotvec, scene.CAP_HEIGHT if rotvec[0] == np.pi else scene.OUTER_HALF)
    assert _tilt_deg(backend, "pink_cap") > 80
    expert.correct_from_here()
    t = _run_until(backend, expert, lambda: backend.task_state().progress >= 2, 1800)
    assert backend.task_state().progress >= 2, expert.steps
    assert not backend.task_state().failed
    assert t < 25 * 60


def test_correct_from_here_puts_down_a_block_held_tilted_and_grasps_it_again(backend: SimBackend) -> None:
    # The policy's grasp left the block hanging at 30 degrees in the pads: lowered like that it
    # would jam on the socket's rim. The expert stands it up in the hand on a free spot, lets go
    # and grasps it square.
    backend.reset(0)
    expert = ScriptedExpert(backend, seed=1)
    _run_until(backend, expert, lambda: expert.steps["right"].startswith(("wait_block", "align_block")), 900)
    tool_pos, tool_rot = backend.physics.tcp_pose("right")
    pos, rot = backend.physics.object_pose("white_block")
    turn = pin.exp3(tool_rot[:, 0] * np.radians(30))  # about the axis across the pads: it stays between them
    backend.physics.set_object_pose("white_block", tool_pos + turn @ (pos - tool_pos), mat_to_quat(turn @ rot))
    backend.physics.forward()
    for _ in range(5):
        backend.act(backend.current_action())
    assert _tilt_deg(backend, "white_block") > 20
    expert.correct_from_here()
    steps = set()
    t = _run_until(backend, expert,
                   lambda: steps.add(expert.steps["right"]) or backend.task_state().progress >= 1, 1800)
    assert backend.task_state().progress >= 1, expert.steps
    assert "stand_release_block" in steps  # it let go of the block, stood up, before inserting it
    assert "approach_stand_block" not in steps  # it never fell over to be picked up lying
    assert t < 25 * 60


def test_correct_from_here_stands_up_a_block_jammed_leaning_in_the_socket_in_the_hand(backend: SimBackend) -> None:
    # The state pi_0 and pi_1 leave in most of their failed RaC interventions: the block let go
    # over the socket with its foot in the cavity, leaning 50-55 degrees against the rim (pose
    # from round 2, seed 2014). Grasped as it leans and put down, it fell on its side and the
    # stand-up from there ran past the correction limit; now it is stood up in the hand.
    backend.reset(0)
    expert = ScriptedExpert(backend, seed=1)
    _run_until(backend, expert, lambda: expert.steps["left"] == "hold"
               and expert.steps["right"].startswith(("wait_block", "align_block")), 900)
    assert expert.steps["left"] == "hold"
    ps, rs = backend.physics.object_pose("blue_socket")
    lean = rs @ pin.exp3(np.array([np.radians(53.5), 0.0, 0.0]))  # top towards the socket's -y, away from the handle
    backend.physics.set_object_pose("white_block", ps + rs @ np.array([0.0027, -0.0126, 0.0618]), mat_to_quat(lean))
    backend.physics.forward()
    backend.act(backend.current_action())
    for _ in range(30):
        backend.act(backend.current_action())
    assert 40 < _tilt_deg(backend, "white_block") < 65  # it rests leaning on the rim
    assert backend.task_state().progress == 0
    # as the RaC operator does: back to the sub-task's start region (rule 1), then correct from there
    expert.correct_from_here()
    _run_until(backend, expert, lambda: expert.in_start_region(0, backend.observe()), 8 * 60, recover=True)
    assert expert.in_start_region(0, backend.observe()) and _tilt_deg(backend, "white_block") > 40
    expert.correct_from_here()
    steps = set()
    t = _run_until(backend, expert,
                   lambda: steps.add(expert.steps["right"]) or backend.task_state().progress >= 1, 1800)
    assert backend.task_state().progress >= 1, (expert.steps, sorted(steps))
    assert not backend.task_state().failed
    assert "stand_turn_block" in steps  # turned upright in the pads
    assert "approach_stand_block" not in steps  # it never fell over to be picked up lying
    assert t < 25 * 60  # OperatorConfig.correct_timeout_s


def test_recover_sets_a_held_block_down_instead_of_carrying_it_off(backend: SimBackend) -> None:
    # Recovering to sub-task 1's start region (both arms home) while the right arm lowers the block
    # into the socket: the right arm lets go of it there (it drops in and the sub-task is done) and
    # leaves; no part is carried along (the socket lifted off the table, the block dropped on its side).
    backend.reset(3)
    expert = ScriptedExpert(backend, seed=3)
    _run_until(backend, expert, lambda: expert.steps["right"] == "lower_block", 1200)
    assert expert.steps["right"] == "lower_block"
    expert.correct_from_here()
    highest = [0.0]

    def home() -> bool:
        highest[0] = max(highest[0], float(backend.physics.object_pose("blue_socket")[0][2]))
        return expert.in_start_region(None, backend.observe())

    t = _run_until(backend, expert, home, 8 * 60, recover=True)  # OperatorConfig.recover_timeout_s
    assert expert.in_start_region(None, backend.observe()), expert.steps
    assert t < 8 * 60
    assert highest[0] < 0.005  # the socket never left the table
    assert backend.task_state().progress == 1 and not backend.task_state().failed  # the block stands in the socket
    assert backend.physics.gripper_opening("right") > 0.075


HANDOVERS = Path(__file__).parent / "data"


def _restore_handover(backend: SimBackend, name: str):
    """The recorded hand-over ``name`` (data/README.md), restored into ``backend``."""
    rec = np.load(HANDOVERS / name)
    backend.reset(int(rec["seed"]))
    assert rec["state"].shape == backend.get_state().shape, "the scene changed since the state was recorded"
    backend.set_state(rec["state"])
    return rec


def _take_over(backend: SimBackend, held: np.ndarray):
    """As RacOperator takes over: the expert drives the arms from here, its actions go through the
    station's safety filter from the command the robot ``held``."""
    config = OperatorConfig()
    expert = ScriptedExpert(backend, noise=config.noise)
    obs = backend.observe()
    expert.take_over(obs)
    safety = SafetyFilter(SafetyConfig.from_bounds(backend.action_spec.low, backend.action_spec.high))
    safety.reset(held)
    return config, expert, safety, obs


def test_recovery_beside_the_left_gripper_carries_the_block_aside_without_a_collision_lock(
        backend: SimBackend) -> None:
    # Recorded: the state when the RaC operator took over in round 2 on pi_1, seed 2142
    # (data/README.md): the policy stalled with the block over the socket, the right tool 5.5 cm
    # from the left one holding the socket's handle. Lowering the block there ran the right palm
    # into the left gripper and the arms locked (0.52 s): the episode failed in recovery, as six of
    # the round's 108 interventions did.
    rec = _restore_handover(backend, "rac_pi1_seed2142_block_beside_left.npz")
    subtask = int(rec["subtask"])
    assert backend.task_state().progress == subtask == 0  # insert_block
    config, expert, safety, obs = _take_over(backend, rec["held"])
    # as RacOperator recovers: until the sub-task's start region (or the recovery's time limit)
    for _ in range(int(config.recover_timeout_s * backend.control_hz)):
        if expert.in_start_region(subtask, obs) or backend.task_state().failed:
            break
        backend.act(safety.filter(expert.recover_action(obs), Actor.HUMAN).action)
        obs = backend.observe()
    assert not backend.task_state().failed, backend.task_state()
    assert expert.in_start_region(subtask, obs), expert.steps
    expert.take_over(obs)  # then corrects
    for _ in range(int(config.correct_timeout_s * backend.control_hz)):
        if backend.task_state().progress > subtask or backend.task_state().failed:
            break
        backend.act(safety.filter(expert.act(obs), Actor.HUMAN).action)
        obs = backend.observe()
    assert backend.task_state().progress > subtask and not backend.task_state().failed, expert.steps


def test_correct_from_here_seats_the_cap_when_the_policy_hands_over_a_wound_wrist(backend: SimBackend) -> None:
    # Recorded, not built: the simulator's state (SimBackend.get_state) when the RaC operator
    # marked correcting in round 1 on pi_0, seed 1113 (data/README.md). The policy left the right
    # arm's last joint wound 5.46 of its 2 pi rad; turning the short way to the cap's grasp yaw ran
    # it into its limit and the tool stalled in approach_cap until the correction timed out.
    rec = _restore_handover(backend, "rac_pi0_seed1113_wound_wrist.npz")
    subtask = int(rec["subtask"])
    assert backend.task_state().progress == subtask == 1  # seat_cap
    assert backend.physics.joint_positions("right")[6] > scene.XARM7_LIMITS[6][1] - 1.0
    # as RacOperator corrects: the expert takes over the arms' motion at the mark
    config, expert, safety, obs = _take_over(backend, rec["held"])
    limit = int(config.correct_timeout_s * backend.control_hz)
    steps = set()
    for _ in range(limit):
        if backend.task_state().progress > subtask:
            break
        backend.act(safety.filter(expert.act(obs), Actor.HUMAN).action)
        obs = backend.observe()
        steps.add(expert.steps["right"])
    assert backend.task_state().progress > subtask, (expert.steps, sorted(steps))
    assert not backend.task_state().failed


def test_recovery_unwinds_a_wound_wrist_and_keeps_the_target_by_the_tool(backend: SimBackend) -> None:
    # The policy can hand over with the right arm's last joint wound most of a revolution, which
    # the tool's rotation vector does not show (it wraps). Recovering, the short turn to the home
    # yaw ran that joint into its limit and the IK turned the tool with the other joints: the
    # targets the robot got led the tool by 48 mm (median; 140 mm 90th percentile), and the arm
    # reached home after 4.8 s in a contorted posture (the base turned half a revolution, the
    # wrist still wound 1.6 rad). Turned the long way, as correction turns it (``_wrist_turn``),
    # the wrist unwinds: 14 mm median, 77 mm 90th percentile, home after 3.1 s.
    backend.reset(7)
    q = np.array(scene.HOME_Q)
    q[0] = 0.5  # turned away from home, so that recovery has to move the arm too
    q[6] = scene.XARM7_LIMITS[6][1] - 0.3  # wound: 0.3 rad short of its limit
    physics = backend.physics
    physics.data.qpos[physics.arm_qpos["right"]] = q
    physics.set_joint_targets("right", q)
    physics.forward()
    config, expert, safety, obs = _take_over(backend, backend.current_action())
    assert not expert.in_start_region(0, obs)
    leads = []  # how far each target the robot got was from the tool (m)
    for _ in range(int(config.recover_timeout_s * backend.control_hz)):  # as RacOperator recovers
        if expert.in_start_region(0, obs):
            break
        tool = physics.tcp_pose_base("right")[0]
        applied = backend.act(safety.filter(expert.recover_action(obs), Actor.HUMAN).action)
        leads.append(float(np.linalg.norm(applied.action[7:10] - tool)))
        obs = backend.observe()
    assert expert.in_start_region(0, obs), expert.steps
    # (recovering from an unwound wrist, moving at its speed, the target leads by 12-15 mm)
    assert np.median(leads) < 0.025 and np.percentile(leads, 90) < 0.1, np.percentile(leads, [50, 90, 100])
    q = physics.joint_positions("right")
    assert abs(q[6] - scene.HOME_Q[6]) < 0.5, q  # unwound
    assert np.abs(q - scene.HOME_Q).max() < 0.5, q  # and the arm in its home posture
