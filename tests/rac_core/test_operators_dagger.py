"""The dagger oracle on the real simulator: the policy drives, the scripted expert labels every tick."""

from __future__ import annotations

import numpy as np
import pytest

from rac_core.arbitration import ArbitrationMode
from rac_core.operators import DaggerOperator, DemoOperator
from rac_core.scripted_policies import WeakExpertPolicy
from rac_core.sim.env import SimBackend, SimConfig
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


def _replay(backend, spec, records):
    """A fresh oracle labels the recorded ticks (their observations, sub-tasks and executed
    actions) on a simulator reset to the episode's start: the labels it gives."""
    backend.reset(spec.seed)
    oracle = DaggerOperator(backend)
    oracle.begin_episode(spec, backend)
    return oracle, [oracle.label(r.observation, r.frame.subtask, r.frame.action) for r in records]


def test_the_oracle_labels_the_experts_own_states_with_about_the_experts_own_actions(backend):
    # the expert drives a demonstration; labelling its states as if it had been driving there
    # gives back about what it did: the same gripper, targets mostly within a few millimetres
    raw = Collect()
    config = StationConfig(control_hz=backend.control_hz, realtime=False, max_episode_s=8.0)
    loop = StationLoop(backend, human=DemoOperator(backend), config=config, subscribers=[raw])
    spec = EpisodeSpec(mode=ArbitrationMode.DEMO, seed=4)
    loop.run_episode(spec)
    assert len(raw.records) == 480
    oracle, labels = _replay(backend, spec, raw.records)
    labels, executed = np.stack(labels), np.stack([r.frame.action for r in raw.records])
    gap_mm = 1000 * np.maximum(np.linalg.norm(labels[:, 0:3] - executed[:, 0:3], axis=1),
                               np.linalg.norm(labels[:, 7:10] - executed[:, 7:10], axis=1))
    # (the large gaps are the accelerations: from standstill the expert creeps, the label is at speed)
    assert np.median(gap_mm) < 1.5 and (gap_mm < 5.0).mean() > 0.85, (np.median(gap_mm), (gap_mm < 5.0).mean())
    assert np.abs(labels[:, [6, 13]] - executed[:, [6, 13]]).max() < 0.25  # a gripper flip differs by a tick at most
    assert oracle.stats.frames == 480
    assert np.ptp(executed[:, :3], axis=0).max() > 0.05  # the arms moved: the check covers motion, not a hold


def test_a_stalled_policys_states_are_labelled_with_the_motion_the_expert_makes_there(backend):
    # the policy holds the arms at home for a second; the expert would be on its way to the
    # handle and the block: each label leads the tools towards them at the expert's speed, not a
    # creep that continues the policy's standstill (the error a label continuing it would carry)
    obs = backend.reset(6)
    oracle = DaggerOperator(backend)
    oracle.begin_episode(EpisodeSpec(mode=ArbitrationMode.DAGGER, seed=6), backend)
    hold = np.asarray(backend.current_action(), dtype=np.float64)
    leads = []
    for _ in range(60):
        label = oracle.label(obs, backend.task_state().subtask, hold)
        leads.append([np.linalg.norm(label[i : i + 3] - hold[i : i + 3]) for i in (0, 7)])
        backend.act(hold)
        obs = backend.observe()
    leads_mm = 1000 * np.array(leads)
    assert leads_mm.min() > 5.0, leads_mm.min(axis=0)  # both arms, every tick
    assert oracle.stats.differing == 60


def test_a_dagger_episode_runs_the_policy_and_records_the_oracles_labels_as_human_frames(backend):
    oracle = DaggerOperator(backend)
    labelled, raw = Collect(), Collect()
    policy = WeakExpertPolicy(backend, failure_rate=1.0, seed=3)  # a mistake in every sub-task
    config = StationConfig(control_hz=backend.control_hz, realtime=False, max_episode_s=15.0)
    loop = StationLoop(backend, policy=policy, human=oracle, config=config,
                       subscribers=[oracle.labelling(labelled), raw])
    spec = EpisodeSpec(mode=ArbitrationMode.DAGGER, seed=2)
    summary = loop.run_episode(spec)

    n = summary.length
    assert n == len(labelled.records) == len(raw.records) > 0
    # the policy drove every tick: no takeover, the loop's own frames are the policy's
    assert summary.interventions == 0 and summary.human_frames == 0 and not summary.intervened
    assert all(r.frame.actor == Actor.POLICY and r.frame.phase == "policy" for r in raw.records)
    # what the recorder gets: every frame the oracle's, a human correction frame; the episode intervened
    assert all(r.frame.actor == Actor.HUMAN and r.frame.segment == SegmentKind.CORRECTION
               and r.frame.phase == "policy" and not r.frame.clutch for r in labelled.records)
    assert labelled.summary.human_frames == n and labelled.summary.intervened
    assert labelled.summary.interventions == 0 and labelled.summary.outcome == summary.outcome
    for got, loop_frame in zip(labelled.records, raw.records, strict=True):
        assert np.array_equal(got.frame.state, loop_frame.frame.state)
        assert np.array_equal(got.frame.privileged, loop_frame.frame.privileged)
        assert got.frame.action.dtype == np.float32 and got.frame.action.shape == (14,)

    labels = np.stack([r.frame.action for r in labelled.records])
    executed = np.stack([r.frame.action for r in raw.records])
    gaps = np.abs(labels - executed).max(axis=1)
    # the weak policy's mistakes: where it errs, the stored target is the expert's, not the policy's
    assert (gaps > 1e-3).sum() >= 20, gaps.max()
    assert oracle.stats.frames == n and 20 <= oracle.stats.differing < n

    # each label is the expert's action given what the frame records and what the robot held:
    # a fresh oracle, on a simulator reset to the start, gives the same labels
    _, replayed = _replay(backend, spec, raw.records)
    assert np.abs(np.stack(replayed).astype(np.float32) - labels).max() < 1e-6
