"""The weak policy: the scripted expert with injected mistakes, run through the chunk runner on the sim."""

from __future__ import annotations

import numpy as np
import pytest

from rac_core.errors import InvalidInput
from rac_core.scripted_policies import WeakExpertPolicy
from rac_core.runtime import ChunkRunner
from rac_core.sim.env import SimBackend


@pytest.fixture(scope="module")
def backend():
    b = SimBackend()
    b.connect()
    yield b
    b.close()


def run_episode(backend: SimBackend, policy: WeakExpertPolicy, seed: int, max_ticks: int):
    """Drive one episode through the asynchronous runner, waiting for chunks between ticks (sim time)."""
    runner = ChunkRunner(policy)
    try:
        obs = backend.reset(seed)
        runner.reset(backend.current_action())
        assert runner.prime(obs.to_dict(), timeout_s=10)
        for _ in range(max_ticks):
            backend.act(runner.step(obs.to_dict()).action)
            obs = backend.observe()
            runner.wait_for_chunk(10)
            if backend.task_state().done:
                break
        return backend.task_state(), runner.stats
    finally:
        runner.close()


@pytest.mark.slow
def test_without_mistakes_it_solves_the_task_and_with_them_it_gets_stuck(backend) -> None:
    state, stats = run_episode(backend, WeakExpertPolicy(backend, failure_rate=0.0, seed=1), seed=0, max_ticks=2400)
    assert state.success and stats.stall_ticks == 0
    weak = WeakExpertPolicy(backend, failure_rate=1.0, seed=1)
    state, _ = run_episode(backend, weak, seed=0, max_ticks=1200)
    assert weak.errors_injected >= 1
    assert not state.success and state.progress < 3


def test_the_failure_rate_is_the_share_of_subtasks_with_a_mistake(backend) -> None:
    obs = backend.reset(0).to_dict()
    policy = WeakExpertPolicy(backend, failure_rate=0.3, seed=2)
    drawn = 0
    for _ in range(150):
        policy.reset()
        for subtask in range(3):
            policy.infer({**obs, "subtask": subtask})
            drawn += policy.error is not None
    assert drawn / 450 == pytest.approx(0.3, abs=0.07)


def test_consecutive_chunks_continue_each_other(backend) -> None:
    obs = backend.reset(0).to_dict()
    policy = WeakExpertPolicy(backend, failure_rate=0.0, chunk_size=8, seed=3)
    assert policy.metadata.chunk_size == 8 and "failure_rate=0" in policy.metadata.name
    first = policy.infer(obs)
    second = policy.infer(obs)
    assert first.shape == (8, 14) and np.all(np.isfinite(first))
    # the second chunk starts where the first one is abandoned (its action 4), not where it began
    assert np.linalg.norm(second[0, :3] - first[4, :3]) < np.linalg.norm(second[0, :3] - first[0, :3]) + 1e-9
    assert np.linalg.norm(second[0, :3] - first[4, :3]) < 0.01


def test_bad_settings_are_refused(backend) -> None:
    with pytest.raises(InvalidInput, match="failure_rate"):
        WeakExpertPolicy(backend, failure_rate=1.5)
    with pytest.raises(InvalidInput, match="chunk_size"):
        WeakExpertPolicy(backend, chunk_size=1)
