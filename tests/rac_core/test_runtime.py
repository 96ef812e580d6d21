"""The asynchronous chunk runner: half-way requests, latency compensation, stalls, no blocking, swaps."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from rac_core.errors import InvalidInput
from rac_core.runtime import ChunkRunner, ChunkRunnerConfig, Policy, PolicyMetadata
from rac_core.station.virtual_time import VirtualTimeRunner

HOLD = np.full(14, -1.0)


class TickPolicy(Policy):
    """Action k of a chunk inferred from the observation of tick t is ``[t + k, tag, 0...]``.

    With ``gated`` set, each inference waits until the test releases it, so lateness is exact.
    """

    def __init__(self, horizon: int = 10, tag: float = 1.0, gated: bool = False, fail: bool = False,
                 request_at: int | None = None) -> None:
        self.horizon, self.tag, self.fail, self.request_at = horizon, tag, fail, request_at
        self.gate = threading.Semaphore(0) if gated else None
        self.seen_ticks: list[int] = []
        self.resets = 0

    @property
    def metadata(self) -> PolicyMetadata:
        return PolicyMetadata(name=f"tick-{self.tag}", chunk_size=self.horizon, request_at=self.request_at)

    def infer(self, observation):
        self.seen_ticks.append(int(observation["tick"]))
        if self.gate is not None:
            self.gate.acquire()
        if self.fail:
            raise RuntimeError("policy exploded")
        chunk = np.zeros((self.horizon, 14))
        chunk[:, 0] = observation["tick"] + np.arange(self.horizon)
        chunk[:, 1] = self.tag
        return chunk

    def reset(self) -> None:
        self.resets += 1


def obs(tick: int) -> dict:
    return {"tick": tick, "state": np.zeros(40, dtype=np.float32)}


@pytest.fixture
def make_runner():
    runners = []

    def make(policy: Policy, **config) -> ChunkRunner:
        runner = ChunkRunner(policy, ChunkRunnerConfig(**config))
        runner.reset(HOLD)
        runners.append(runner)
        return runner

    yield make
    for runner in runners:
        runner.close()


def test_requests_at_half_way_and_serves_the_action_of_each_tick(make_runner) -> None:
    policy = TickPolicy(horizon=10)
    runner = make_runner(policy)
    assert runner.prime(obs(0), timeout_s=5)
    served, indices = [], []
    for tick in range(40):
        step = runner.step(obs(tick))
        served.append(step.action[0])
        indices.append(step.index)
        assert runner.wait_for_chunk(5)  # fast inference: lands before the next tick
    assert policy.seen_ticks == [0, 5, 10, 15, 20, 25, 30, 35]  # every H/2 ticks
    assert served == list(range(40))  # every tick gets the action meant for it
    assert max(indices) == 5  # only the first half (+ the tick of the request) of a chunk runs
    assert runner.stats.stall_ticks == 0 and runner.stats.chunks == 8


def _requests(runner, ticks: int) -> list[int]:
    for tick in range(ticks):
        runner.step(obs(tick))
        if hasattr(runner, "wait_for_chunk"):
            assert runner.wait_for_chunk(5)
    return runner.policy.seen_ticks


@pytest.mark.parametrize("runner_kind", ["threaded", "virtual time"])
def test_a_policy_that_runs_more_of_each_chunk_is_asked_for_the_next_later(make_runner, runner_kind) -> None:
    def make(policy, **config):
        if runner_kind == "threaded":
            runner = make_runner(policy, **config)
            assert runner.prime(obs(0), timeout_s=5)
            return runner
        runner = VirtualTimeRunner(policy, ChunkRunnerConfig(**config))
        runner.reset(HOLD)
        return runner

    # the policy says "run 8 of my 10 actions": requests every 8 ticks, not every 5
    assert _requests(make(TickPolicy(horizon=10, request_at=8)), 24) == [0, 8, 16]
    # a runner told its own request point (rac eval --request-at) overrides the policy's
    assert _requests(make(TickPolicy(horizon=10, request_at=8), request_at=3), 9) == [0, 3, 6]
    assert _requests(make(TickPolicy(horizon=10)), 15) == [0, 5, 10]  # neither: half the chunk


def test_a_policy_that_runs_its_whole_chunk_never_stalls_the_threaded_runner(make_runner) -> None:
    runner = make_runner(TickPolicy(horizon=10, request_at=10))
    assert runner.prime(obs(0), timeout_s=5)
    served = []
    for tick in range(30):
        served.append(runner.step(obs(tick)).action[0])
        assert runner.wait_for_chunk(5)
    assert runner.policy.seen_ticks == [0, 9, 18, 27]  # asked while the last action is served
    assert served == list(range(30)) and runner.stats.stall_ticks == 0


def test_a_late_chunk_holds_the_robot_and_counts_one_stall(make_runner) -> None:
    policy = TickPolicy(horizon=10, gated=True)
    runner = make_runner(policy)
    policy.gate.release()
    assert runner.prime(obs(0), timeout_s=5)
    steps = [runner.step(obs(t)) for t in range(13)]  # the request of tick 5 never finishes
    assert [s.held for s in steps] == [False] * 10 + [True] * 3
    assert all(s.stalled for s in steps[10:])
    np.testing.assert_array_equal(steps[12].action, steps[9].action)  # hold = last action served
    assert runner.stats.stall_ticks == 3 and runner.stats.stalls == 1
    policy.gate.release()
    assert runner.wait_for_chunk(5)
    step = runner.step(obs(13))
    # the new chunk was inferred from tick 5's observation: the ticks that passed are skipped
    assert not step.held and step.action[0] == 13 and step.index == 8
    assert runner.stats.stall_ticks == 3 and runner.stats.stalls == 1


def test_without_latency_compensation_a_chunk_starts_at_its_first_action(make_runner) -> None:
    policy = TickPolicy(horizon=10, gated=True)
    runner = make_runner(policy, latency_compensation=False, request_at=2)
    policy.gate.release()
    assert runner.prime(obs(0), timeout_s=5)
    for t in range(4):
        runner.step(obs(t))  # request at tick 2
    policy.gate.release()
    assert runner.wait_for_chunk(5)
    step = runner.step(obs(4))
    assert step.index == 0 and step.action[0] == 2  # first action of the chunk from tick 2


def test_step_never_blocks_on_inference(make_runner) -> None:
    policy = TickPolicy(horizon=4, gated=True)  # inference never finishes during this test
    runner = make_runner(policy)
    started = time.perf_counter()
    steps = [runner.step(obs(t)) for t in range(200)]
    elapsed = time.perf_counter() - started
    assert all(s.held and not s.stalled for s in steps)  # waiting for the first chunk, not a stall
    np.testing.assert_array_equal(steps[-1].action, HOLD)
    assert runner.stats.waiting_ticks == 200 and runner.stats.requests == 1
    assert elapsed < 1.0  # 200 ticks while the policy is stuck: the caller never waited on it
    policy.gate.release()


def test_swap_policy_takes_effect_only_at_the_next_episode(make_runner) -> None:
    old, new = TickPolicy(tag=1.0), TickPolicy(tag=2.0)
    runner = make_runner(old)
    runner.prime(obs(0), 5)
    runner.swap_policy(new)
    tags = []
    for t in range(20):
        tags.append(runner.step(obs(t)).action[1])
        runner.wait_for_chunk(5)
    assert set(tags) == {1.0} and runner.policy is old
    runner.reset(HOLD)
    assert runner.policy is new and new.resets == 1
    runner.prime(obs(0), 5)
    assert runner.step(obs(0)).action[1] == 2.0


def test_a_chunk_from_the_previous_episode_is_never_served(make_runner) -> None:
    policy = TickPolicy(horizon=10, gated=True)
    runner = make_runner(policy)
    runner.step(obs(100))  # requests a chunk for tick 100 of episode 1; still running
    runner.reset(HOLD)
    policy.gate.release()  # episode 1's chunk finishes now
    policy.gate.release()
    assert runner.prime(obs(0), timeout_s=5)
    step = runner.step(obs(0))
    assert step.action[0] == 0 and runner.stats.chunks == 1


def test_flush_drops_the_current_chunk_and_requests_afresh(make_runner) -> None:
    policy = TickPolicy(horizon=10)
    runner = make_runner(policy)
    runner.prime(obs(0), 5)
    for t in range(3):
        runner.step(obs(t))
    runner.flush(hold_action=np.zeros(14))
    step = runner.step(obs(3))
    assert step.held and not step.stalled and step.action[0] == 0.0
    assert runner.wait_for_chunk(5)
    assert runner.step(obs(4)).action[0] == 4 and policy.seen_ticks == [0, 3]


def test_failing_or_invalid_policies_hold_and_are_reported(make_runner) -> None:
    runner = make_runner(TickPolicy(fail=True))
    assert runner.prime(obs(0), 5)
    step = runner.step(obs(0))
    assert step.held and runner.stats.failures == 1 and "policy exploded" in runner.stats.last_error

    class Wrong(TickPolicy):
        def infer(self, observation):
            return np.full((10, 14), np.nan)

    runner = make_runner(Wrong())
    runner.prime(obs(0), 5)
    assert runner.step(obs(0)).held and "non-finite" in runner.stats.last_error

    class BadMeta(TickPolicy):
        @property
        def metadata(self):
            return PolicyMetadata(name="bad", chunk_size=10, action_dim=7)

    with pytest.raises(InvalidInput, match="action_dim=7"):
        ChunkRunner(BadMeta())
