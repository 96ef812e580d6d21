"""The station loop on the real simulator, headless: rules 1 and 2 per mode, labels, timing."""

from __future__ import annotations

from itertools import groupby

import numpy as np
import pytest

from rac_core.arbitration import ArbitrationMode, Event
from rac_core.errors import Conflict
from rac_core.operators import DemoOperator, HgDaggerOperator, OperatorConfig, RacOperator
from rac_core.scripted_policies import WeakExpertPolicy
from rac_core.runtime import Policy, PolicyMetadata
from rac_core.sim.env import SimBackend, SimConfig
from rac_core.station import EpisodeSpec, StationConfig, StationLoop, Subscriber
from rac_core.vocabulary import Actor, Outcome
from tests.conftest import can_raise_thread_priority
from tests.waiting import wait_until


class Collect(Subscriber):
    def __init__(self):
        self.records = []
        self.summary = None
        self.started = 0

    def on_episode_start(self, spec, first):
        self.started += 1
        self.records = []

    def on_step(self, record):
        self.records.append(record)

    def on_episode_end(self, summary):
        self.summary = summary


@pytest.fixture(scope="module")
def backend():
    b = SimBackend(SimConfig(episode_seconds=60))
    b.connect()
    yield b
    b.close()


def _loop(backend, human, policy=None, **config):
    sub = Collect()
    cfg = StationConfig(control_hz=backend.control_hz, realtime=False, **config)
    return StationLoop(backend, policy=policy, human=human, config=cfg, subscribers=[sub]), sub


def _runs(records):
    return [(k, len(list(g))) for k, g in groupby(r.frame.segment.value for r in records)]


def test_demo_episode_is_all_human_demo_frames_and_succeeds(backend):
    loop, sub = _loop(backend, DemoOperator(backend))
    summary = loop.run_episode(EpisodeSpec(mode=ArbitrationMode.DEMO, seed=1))
    assert summary.outcome == Outcome.SUCCESS and summary.progress == 3
    assert summary.length == len(sub.records) == summary.human_frames
    assert _runs(sub.records) == [("demo", summary.length)]
    assert [r.frame.frame_index for r in sub.records] == list(range(summary.length))
    assert all(r.frame.actor == Actor.HUMAN for r in sub.records)


def test_rac_intervention_is_recovery_then_correction_and_ends_the_episode(backend):
    policy = WeakExpertPolicy(backend, failure_rate=1.0, seed=3)
    op = RacOperator(backend, OperatorConfig(patience_s=6.0))
    loop, sub = _loop(backend, op, policy)
    summary = loop.run_episode(EpisodeSpec(mode=ArbitrationMode.RAC, seed=4))
    runs = [k for k, _ in _runs(sub.records)]
    assert runs == ["policy", "recovery", "correction"], runs
    assert summary.intervened and summary.interventions == 1
    assert summary.end_event in (Event.END_INTERVENTION, Event.TASK_SUCCESS, Event.TASK_FAILURE)
    # rule 2: the last recorded frame is the intervention's last human frame
    assert sub.records[-1].frame.actor == Actor.HUMAN
    iv = op.interventions[0]
    assert sub.records[iv.start].frame.segment.value == "recovery"
    assert sub.records[iv.mark].frame.segment.value == "correction"
    assert summary.human_frames == len(sub.records) - iv.start


def test_rule2_only_operator_corrects_from_where_it_is_and_ends_the_episode(backend):
    policy = WeakExpertPolicy(backend, failure_rate=1.0, seed=3)
    op = RacOperator(backend, OperatorConfig(patience_s=6.0, recover=False))
    loop, sub = _loop(backend, op, policy)
    summary = loop.run_episode(EpisodeSpec(mode=ArbitrationMode.RAC, seed=4))
    runs = [k for k, _ in _runs(sub.records)]
    assert runs == ["policy", "correction"], runs  # no recovery frame at all
    assert summary.intervened and summary.interventions == 1
    assert sub.records[-1].frame.actor == Actor.HUMAN  # rule 2 still ends the episode
    iv = op.interventions[0]
    assert iv.mark == iv.start and sub.records[iv.start].frame.segment.value == "correction"


def test_hg_dagger_policy_resumes_after_hand_back(backend):
    policy = WeakExpertPolicy(backend, failure_rate=1.0, seed=5)
    op = HgDaggerOperator(backend, OperatorConfig(patience_s=6.0))
    loop, sub = _loop(backend, op, policy)
    summary = loop.run_episode(EpisodeSpec(mode=ArbitrationMode.HG_DAGGER, seed=6))
    runs = [k for k, _ in _runs(sub.records)]
    assert "recovery" not in runs
    assert runs[:3] == ["policy", "correction", "policy"], runs
    assert summary.intervened


def test_eval_has_no_human_and_same_seed_repeats_exactly(backend):
    def run():
        policy = WeakExpertPolicy(backend, failure_rate=0.0, seed=7)
        loop, sub = _loop(backend, None, policy, max_episode_s=8)
        summary = loop.run_episode(EpisodeSpec(mode=ArbitrationMode.EVAL, seed=8))
        return summary, np.stack([r.frame.action for r in sub.records])

    (a, actions_a), (_b, actions_b) = run(), run()
    assert a.human_frames == 0 and not a.intervened
    assert a.length == 8 * 60 and a.failure_reason == "time limit"
    np.testing.assert_array_equal(actions_a, actions_b)


def test_threaded_loop_runs_in_real_time_and_refuses_a_second_episode(backend):
    policy = WeakExpertPolicy(backend, failure_rate=0.0, seed=9)
    sub = Collect()
    loop = StationLoop(backend, policy=policy, config=StationConfig(control_hz=backend.control_hz, max_episode_s=1.0),
                       subscribers=[sub])
    loop.start()
    try:
        loop.start_episode(EpisodeSpec(mode=ArbitrationMode.EVAL, seed=1))
        with pytest.raises(Conflict):
            loop.start_episode(EpisodeSpec(mode=ArbitrationMode.EVAL, seed=2))
        wait_until(lambda: sub.summary is not None, 10, "the threaded loop never ended its episode")
        assert sub.summary.length == 60
        times = np.array([r.frame.t_wall for r in sub.records])
        # real time: the loop sleeps to nominal tick times, so 60 ticks never take less than a second
        # (a loaded machine may take longer: late slots are dropped and counted, not burst)
        assert times[-1] - times[0] >= 59 / 60 - 0.02
        assert np.all(np.diff(times) > 0)
        snap = loop.snapshot()
        assert not snap.running and snap.frame == 60
    finally:
        loop.stop()


def _wait_for_nice(loop) -> int:
    wait_until(lambda: loop.control_nice is not None, 5, "the real-time loop thread never asked for a nice level")
    return loop.control_nice


def test_the_real_time_loop_thread_asks_for_cpu_priority_and_nothing_else_does(backend):
    import os

    process_nice = os.getpriority(os.PRIO_PROCESS, 0)
    loop = StationLoop(backend, config=StationConfig(control_hz=backend.control_hz, control_nice=process_nice - 5))
    loop.start()
    try:
        got = _wait_for_nice(loop)
        if can_raise_thread_priority():
            assert got == process_nice - 5  # ahead of the console, the renderer and a local browser
        else:
            assert got == process_nice  # refused: logged, and the loop runs at the process's level
        assert loop.snapshot().running is False and loop._thread.is_alive()
    finally:
        loop.stop()
    assert os.getpriority(os.PRIO_PROCESS, 0) == process_nice  # the rest of the process is untouched

    headless, sub = _loop(backend, human=None)
    headless.start()  # back-to-back ticks must not outrank everything else on the machine
    try:
        # the loop thread would ask before it takes its first episode: once one ran, it had its chance
        headless.start_episode(EpisodeSpec(mode=ArbitrationMode.DEMO, seed=1, max_episode_s=0.1))
        wait_until(lambda: sub.summary is not None, 30, "the headless loop thread never ran its episode")
        assert headless.control_nice is None
    finally:
        headless.stop()


def test_a_thread_the_control_thread_starts_goes_back_to_the_process_priority():
    import os
    import threading

    from rac_core.realtime import priority_as_process, raise_thread_priority

    if not can_raise_thread_priority():
        pytest.skip("this user may not raise a thread's priority (CAP_SYS_NICE)")
    process = os.getpriority(os.PRIO_PROCESS, os.getpid())
    seen = {}

    def control():
        seen["control"] = raise_thread_priority(process - 5)

        def helper():  # as the policy runner's inference thread after a hot swap
            seen["inherited"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
            priority_as_process()
            seen["helper"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

        t = threading.Thread(target=helper)
        t.start()
        t.join()

    t = threading.Thread(target=control)
    t.start()
    t.join()
    assert seen == {"control": process - 5, "inherited": process - 5, "helper": process}


def test_the_snapshot_carries_the_tools_and_joints_a_3d_view_draws(backend):
    from rac_core.se3 import SO3
    from rac_core.sim import scene
    from rac_core.sim.env import R_DOWN
    from rac_core.sim_view import SimRobotView

    backend.reset(seed=4)
    sub = Collect()
    loop = StationLoop(backend, policy=WeakExpertPolicy(backend, failure_rate=0.0, seed=1), subscribers=[sub],
                       config=StationConfig(control_hz=backend.control_hz, realtime=False, max_episode_s=0.5),
                       view=SimRobotView(backend))
    before = loop.snapshot()
    np.testing.assert_allclose([p.position for p in before.tool_poses], backend.gripper_sites(), atol=1e-9)
    np.testing.assert_array_equal(before.joint_positions, backend.physics.data.qpos)

    loop.run_episode(EpisodeSpec(mode=ArbitrationMode.EVAL, seed=5))
    after = loop.snapshot()
    last = sub.records[-1].frame.action.astype(np.float64)
    for i, arm in enumerate(("left", "right")):
        pose = after.tool_poses[i]
        np.testing.assert_allclose(pose.position, last[7 * i: 7 * i + 3] + scene.ARM_BASES[arm], atol=1e-6)
        want = SO3.exp(last[7 * i + 3: 7 * i + 6]).as_matrix() @ R_DOWN  # the sim's tool rotation convention
        np.testing.assert_allclose(SO3(np.asarray(pose.wxyz)).as_matrix(), want, atol=1e-6)
    np.testing.assert_array_equal(after.joint_positions, backend.physics.data.qpos)
    assert not np.array_equal(after.joint_positions, before.joint_positions)  # the arms moved
    with pytest.raises(ValueError):
        after.joint_positions[0] = 1.0  # shared with other threads: read-only

    plain = StationLoop(backend, config=StationConfig(control_hz=backend.control_hz, realtime=False))
    assert plain.snapshot().tool_poses == () and plain.snapshot().joint_positions is None


class _Scripted(Policy):
    """Chunks of ``motion(state, tick)``: the tool poses of the state moved by a scripted offset."""

    def __init__(self, motion):
        self.motion, self.tick = motion, 0

    @property
    def metadata(self):
        return PolicyMetadata(name="scripted", chunk_size=8)

    def infer(self, observation):
        s = np.asarray(observation["state"], dtype=np.float64)
        out = []
        for _ in range(8):
            self.tick += 1
            out.append(self.motion(s, self.tick))
        return np.asarray(out)


def _hold_pose(state, right_grip=0.0, lift=0.0):
    left = np.r_[state[0:3], state[3:6], 0.0]
    right = np.r_[state[16:19] + [0.0, 0.0, lift], state[19:22], right_grip]
    return np.r_[left, right]


def _engage_reason(backend, policy, seed):
    op = RacOperator(backend, OperatorConfig())
    loop, sub = _loop(backend, op, policy)
    loop.run_episode(EpisodeSpec(mode=ArbitrationMode.RAC, seed=seed))
    assert op.interventions, "the operator never stepped in"
    return op.interventions[0]


def test_rac_operator_steps_in_when_a_gripper_closes_on_nothing(backend):
    # The right arm closes its gripper in the air while moving: a missed grasp, seen at once,
    # long before the sub-task's 12 s patience or the 0.5 s stall test.
    policy = _Scripted(lambda s, t: _hold_pose(s, right_grip=1.0, lift=0.002 * np.sin(t / 20)))
    iv = _engage_reason(backend, policy, seed=8)
    assert iv.reason == "the right gripper closed on nothing"
    assert iv.start < 60  # within a second of the close


def test_rac_operator_steps_in_when_no_milestone_comes_for_its_patience(backend):
    # Arms that keep moving (no stall) but reach nothing: the milestone clock fires at ~6 s.
    policy = _Scripted(lambda s, t: _hold_pose(s, lift=0.004 * np.sin(t / 15)))
    iv = _engage_reason(backend, policy, seed=9)
    assert iv.reason == "no milestone for 6 s"
    assert 6 * 60 <= iv.start < 7 * 60


class _LiftsBeforeLettingGo(Policy):
    """The expert until it holds the block seated; then it lifts the block straight out, still closed."""

    def __init__(self, backend):
        self.inner, self.lifting_from = WeakExpertPolicy(backend, failure_rate=0.0, chunk_size=8), None
        self.ticks = 0

    @property
    def metadata(self):
        return self.inner.metadata

    def reset(self):
        self.inner.reset()
        self.lifting_from, self.ticks = None, 0

    def infer(self, observation):
        if self.lifting_from is None and self.inner.expert.steps["right"] == "seated_block":
            self.lifting_from = self.ticks
        self.ticks += self.inner.advance
        if self.lifting_from is None:
            return self.inner.infer(observation)
        s = np.asarray(observation["state"], dtype=np.float64)
        hold = np.r_[s[0:3], s[3:6], 1.0, s[16:19] + [0.0, 0.0, 0.015], s[19:22], 1.0]
        return np.tile(hold, (8, 1))


def test_rac_operator_steps_in_when_the_seated_block_is_pulled_out_and_finishes_the_insert(backend):
    # The policy seats the block, then lifts before it lets go (the learned policy's commonest
    # mistake): the operator takes over while the block is still in the socket, before it tips
    # out and falls, and its correction seats and releases it.
    policy = _LiftsBeforeLettingGo(backend)
    iv = _engage_reason(backend, policy, seed=3)
    assert policy.lifting_from is not None, "the expert never held the block seated"
    assert iv.reason == "the seated block is pulled out"
    assert iv.start - policy.lifting_from < 60  # within a second of the lift
    assert iv.completed, iv


def test_the_loop_keeps_a_bounded_window_of_tick_lateness():
    from rac_core.station import LATE_WINDOW_TICKS, LoopStats

    stats = LoopStats()  # a station runs for days: its per-tick lateness must not grow without bound
    stats.late_ms.extend(float(i) for i in range(LATE_WINDOW_TICKS + 10))
    assert len(stats.late_ms) == LATE_WINDOW_TICKS and stats.late_ms[0] == 10.0


class _BlockKnockedOver(Subscriber):
    """Lays the white block on its side as the episode starts: the scene a policy that knocked it over leaves."""

    def __init__(self, backend):
        self.backend = backend

    def on_episode_start(self, spec, first):
        from rac_core.sim.physics import mat_to_quat

        phys = self.backend.physics
        pos, _ = phys.object_pose("white_block")
        lying = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # its axis along world -y
        phys.set_object_pose("white_block", np.array([pos[0], pos[1], 0.02]), mat_to_quat(lying))
        phys.forward()

    def on_step(self, record):
        pass

    def on_episode_end(self, summary):
        pass


def test_rac_operator_finishes_an_intervention_that_finds_the_block_on_its_side(backend):
    # The policy stalls with the block lying on its side: the operator steps in, recovers, stands
    # the block up, inserts it and ends the intervention completed, inside its correction limit.
    policy = _Scripted(lambda s, t: _hold_pose(s))
    op = RacOperator(backend, OperatorConfig())
    loop, sub = _loop(backend, op, policy, max_episode_s=60)
    loop.subscribers.insert(0, _BlockKnockedOver(backend))
    summary = loop.run_episode(EpisodeSpec(mode=ArbitrationMode.RAC, seed=5))
    iv = op.interventions[0]
    assert iv.reason == "the policy stalls"
    assert iv.completed, (iv, summary.progress, backend.task_state().failure_reason)
    assert summary.progress == 1 and not backend.task_state().failed
    assert (iv.end - iv.mark) / backend.control_hz < OperatorConfig().correct_timeout_s


class _TiltsTheSocket(Policy):
    """The expert until the left arm holds the socket at the assembly point; then it lifts the socket
    and rolls the left tool, the socket swinging out of upright in its hand."""

    def __init__(self, backend):
        self.inner, self.tilting = WeakExpertPolicy(backend, failure_rate=0.0, chunk_size=8), False

    @property
    def metadata(self):
        return self.inner.metadata

    def reset(self):
        self.inner.reset()
        self.tilting = False

    def infer(self, observation):
        self.tilting = self.tilting or self.inner.expert.steps["left"] == "hold"
        if not self.tilting:
            return self.inner.infer(observation)
        s = np.asarray(observation["state"], dtype=np.float64)
        left = np.r_[s[0:3] + [0.0, 0.0, 0.003], s[3:6] + [0.0, 0.012, 0.0], 1.0]
        return np.tile(np.r_[left, s[16:19], s[19:22], 1.0], (8, 1))  # the right arm keeps what it holds


def test_rac_operator_steps_in_when_the_socket_it_carries_starts_to_tip(backend):
    # A socket lifted and tilting in the policy's hand falls on its side a moment later, beyond
    # what the operator can set right: it steps in at the tilt's onset and finishes the sub-task.
    iv = _engage_reason(backend, _TiltsTheSocket(backend), seed=2)
    assert iv.reason == "the socket tips"
    assert iv.completed, iv
