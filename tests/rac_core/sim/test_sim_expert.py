"""Scripted expert: full episodes, "correct from here" after a disturbance, and "recover" to the start region."""

from __future__ import annotations

import numpy as np
import pytest

from rac_core.sim import scene
from rac_core.sim.env import SimBackend
from rac_core.sim.expert import ScriptedExpert, run_episode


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
