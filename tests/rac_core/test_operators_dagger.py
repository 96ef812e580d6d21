"""The dagger oracle on the real simulator: the policy drives, the scripted expert drives its segments in forks."""

from __future__ import annotations

import numpy as np
import pytest

from rac_core.arbitration import ArbitrationMode
from rac_core.operators import DaggerOperator
from rac_core.scripted_policies import WeakExpertPolicy
from rac_core.sim.env import SimBackend, SimConfig
from rac_core.sim.expert import ScriptedExpert
from rac_core.station import EpisodeSpec, StationConfig, StationLoop, Subscriber
from rac_core.vocabulary import Actor, SegmentKind


class Collect(Subscriber):
    def __init__(self):
        self.records = []
        self.summary = None

    def on_episode_start(self, spec, first):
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


def _expert_ticks(backend, seed, ticks):
    """The noise-free expert drives ``ticks`` ticks from ``reset(seed)``: its actions."""
    obs = backend.reset(seed)
    expert = ScriptedExpert(backend, seed=seed)
    actions = []
    for _ in range(ticks):
        actions.append(expert.act(obs))
        backend.act(actions[-1])
        obs = backend.observe()
    return actions


def test_from_the_experts_own_states_the_oracle_drives_on_as_the_expert_did(backend):
    # the expert drives an episode; at six of its states the oracle takes over in a fork and
    # drives its own 32 ticks: offset by offset they are the expert's next 32 actions, within a
    # few millimetres (its targets continue the tools' observed motion, as the expert's did)
    actions = _expert_ticks(backend, seed=4, ticks=720)
    oracle = DaggerOperator(backend)
    backend.reset(4)
    expert = ScriptedExpert(backend, seed=4)
    oracle.begin_episode(EpisodeSpec(mode=ArbitrationMode.DAGGER, seed=4), backend)
    gaps_mm, obs = [], backend.observe()
    for t in range(720 - 32):
        backend.act(expert.act(obs))
        obs = backend.observe()
        if t % 110 == 60:
            segment = oracle.drive_segment(held=actions[t])
            assert len(segment) == 32
            np.testing.assert_array_equal(backend.observe().state, obs.state)  # the fork changed nothing
            for k, tick in enumerate(segment):
                own = actions[t + 1 + k]
                gaps_mm.append(1000 * max(np.linalg.norm(tick.action[0:3] - own[0:3]),
                                          np.linalg.norm(tick.action[7:10] - own[7:10])))
                assert abs(tick.action[6] - own[6]) < 0.25 and abs(tick.action[13] - own[13]) < 0.25
    gaps_mm = np.array(gaps_mm)
    assert np.median(gaps_mm) < 2.0 and np.percentile(gaps_mm, 90) < 6.0, (np.median(gaps_mm), np.percentile(gaps_mm, 90))
    assert oracle.stats.segments == 6 and oracle.stats.frames == 6 * 32
    assert np.ptp(np.stack(actions)[:, :3], axis=0).max() > 0.05  # the arms moved: the check covers motion, not a hold


def test_from_a_stalled_policys_state_the_oracle_drives_towards_the_goal_at_the_experts_speed(backend):
    # the policy holds the arms at home; the expert would be on its way to the handle and the
    # block: the oracle's segment from there moves both tools off, accelerating as the expert
    # does from rest, not a creep that continues the policy's standstill
    obs = backend.reset(6)
    oracle = DaggerOperator(backend)
    oracle.begin_episode(EpisodeSpec(mode=ArbitrationMode.DAGGER, seed=6), backend)
    hold = np.asarray(backend.current_action(), dtype=np.float64)
    for _ in range(30):
        backend.act(hold)
    before = backend.current_action()
    segment = oracle.drive_segment(held=hold)
    moved_mm = [1000 * np.linalg.norm(segment[-1].action[i : i + 3] - hold[i : i + 3]) for i in (0, 7)]
    assert min(moved_mm) > 20.0, moved_mm  # both arms, within half a second
    steps_mm = 1000 * np.linalg.norm(np.diff([t.action[7:10] for t in segment], axis=0), axis=1)
    assert steps_mm[-1] > steps_mm[0]  # accelerating
    np.testing.assert_array_equal(backend.current_action(), before)  # the robot still holds where it held


def test_a_dagger_episode_records_the_policys_ticks_and_the_oracles_segments(backend):
    policy = lambda: WeakExpertPolicy(backend, failure_rate=1.0, seed=3)  # noqa: E731 (a mistake in every sub-task)
    config = StationConfig(control_hz=backend.control_hz, realtime=False, max_episode_s=15.0)
    spec = EpisodeSpec(mode=ArbitrationMode.DAGGER, seed=2)
    # the same episode without the oracle's segments: what the policy does alone
    alone = Collect()
    StationLoop(backend, policy=policy(), human=DaggerOperator(backend), config=config,
                subscribers=[alone]).run_episode(spec)

    oracle = DaggerOperator(backend)
    labelled, raw = Collect(), Collect()
    loop = StationLoop(backend, policy=policy(), human=oracle, config=config,
                       subscribers=[oracle.labelling(labelled), raw])
    summary = loop.run_episode(spec)

    n = summary.length
    # the forks changed nothing: the policy's episode is the one it drove alone
    assert n == len(raw.records) == len(alone.records) > 0
    for a, b in zip(alone.records, raw.records, strict=True):
        assert np.array_equal(a.frame.state, b.frame.state) and np.array_equal(a.frame.action, b.frame.action)
    assert summary.interventions == 0 and summary.human_frames == 0 and not summary.intervened

    frames = [r.frame for r in labelled.records]
    assert [f.frame_index for f in frames] == list(range(len(frames)))
    mine = [f for f in frames if f.actor == Actor.POLICY]
    ours = [f for f in frames if f.actor == Actor.HUMAN]
    # the policy's frames, as the loop recorded them, in order
    assert len(mine) == n
    for got, loop_frame in zip(mine, raw.records, strict=True):
        assert np.array_equal(got.state, loop_frame.frame.state) and np.array_equal(got.action, loop_frame.frame.action)
    # after policy ticks 0, 32, 64, ... a 32-tick segment of the oracle's, human correction frames
    segments, i = [], 0
    while i < len(frames):
        if frames[i].actor == Actor.HUMAN:
            j = i
            while j < len(frames) and frames[j].actor == Actor.HUMAN:
                j += 1
            segments.append((sum(f.actor == Actor.POLICY for f in frames[:i]), j - i))
            i = j
        else:
            i += 1
    expected = list(range(1, n + 1, 32))
    assert [at for at, _ in segments] == expected
    assert all(length == 32 for _, length in segments[:-1]) and 0 < segments[-1][1] <= 32
    assert all(f.segment == SegmentKind.CORRECTION and f.phase == "policy" and not f.clutch for f in ours)
    assert len(ours) == oracle.stats.frames == labelled.summary.human_frames
    assert labelled.summary.length == len(frames) and labelled.summary.intervened
    assert labelled.summary.interventions == 0 and labelled.summary.outcome == summary.outcome
    # an oracle segment's first frame is the state the policy's tick reached; its actions are the
    # expert's and differ from what the weak policy did from there
    first = frames.index(ours[0])
    assert np.array_equal(frames[first].state, raw.records[1].frame.state)
    assert oracle.stats.compared == n - 1 and 0 < oracle.stats.differing <= oracle.stats.compared
    assert oracle.stats.mean_gap_mm > 1.0
