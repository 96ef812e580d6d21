"""The recorder files each episode's furthest milestone on a simulated station, and NULL elsewhere."""

from __future__ import annotations

import pytest

from rac_core.sim.milestones import MILESTONES, MilestoneSubscriber
from rac_core.vocabulary import EpisodeStatus, Protocol
from server.station.collect import CollectPlan, run_collection
from server.station.recorder import EpisodeRecorder, milestone_subscriber
from storage.db import Database
from storage.framestore import FrameStore
from storage.repositories import budget, episodes, experiments, tasks

pytestmark = pytest.mark.slow


def test_a_scripted_demo_episode_is_filed_with_its_furthest_milestone(tmp_path, sqlite_url):
    db = Database(sqlite_url)
    try:
        with db.session() as s:
            task = tasks.create_task(s, name="bimanual-assembly", subtasks=["insert", "seat", "place"])
            exp = experiments.create_experiment(s, name="ms-demo", task_id=task.id, protocol=Protocol.BATCHED_DEMOS,
                                                round_budget=100_000, num_rounds=1)
            budget.open_round(s, exp.id)
            exp_id = exp.id
        # 6 s of the scripted demonstrator: both grippers get their parts, nothing is finished yet
        report = run_collection(db, FrameStore(tmp_path / "frames"),
                                CollectPlan(experiment_id=exp_id, round_index=0, episodes=1, max_episode_s=6.0))
        (result,) = report.episodes
        assert result.summary.progress == 0
        assert MILESTONES.index("block_held") <= result.milestone < MILESTONES.index("block_released")
        with db.session() as s:
            ep = episodes.get_episode(s, result.episode_id)
            assert ep.status == EpisodeStatus.COMPLETE and ep.milestone == result.milestone
    finally:
        db.dispose()


def test_only_a_simulated_backend_gets_a_milestone_tracker(tmp_path, sqlite_url):
    from rac_core.sim.env import SimBackend

    class RobotLike:  # any backend without simulator physics
        physics = None

    assert milestone_subscriber(None) is None and milestone_subscriber(RobotLike()) is None
    assert isinstance(milestone_subscriber(SimBackend()), MilestoneSubscriber)
    db = Database(sqlite_url)
    try:
        assert EpisodeRecorder(db, FrameStore(tmp_path / "frames")).milestones is None
    finally:
        db.dispose()
