"""The furthest milestone of episodes and evaluation trials, through the repositories."""

from __future__ import annotations

import pytest

from rac_core.errors import InvalidInput
from rac_core.vocabulary import EpisodeMode, Outcome, Protocol
from storage.repositories import budget, episodes, evaluations, experiments, tasks


def _round(db) -> int:
    with db.session() as s:
        task = tasks.create_task(s, name="ms-task", subtasks=["a", "b", "c"])
        exp = experiments.create_experiment(s, name="ms-exp", task_id=task.id, protocol=Protocol.BATCHED_DEMOS,
                                            round_budget=10_000, num_rounds=1)
        return budget.open_round(s, exp.id).id


def test_a_finished_episode_keeps_its_furthest_milestone(db):
    round_id = _round(db)
    with db.session() as s:
        tracked = budget.start_episode(s, round_id, mode=EpisodeMode.DEMO).id
        untracked = budget.start_episode(s, round_id, mode=EpisodeMode.DEMO).id
        refused = budget.start_episode(s, round_id, mode=EpisodeMode.DEMO).id
    figures = dict(outcome=Outcome.FAILURE, progress=1, length=50, human_frames=50, intervened=False)
    with db.session() as s:
        budget.finish_episode(s, tracked, milestone=7, **figures)
        budget.finish_episode(s, untracked, **figures)
    with db.session() as s:
        assert episodes.get_episode(s, tracked).milestone == 7
        assert episodes.get_episode(s, untracked).milestone is None
    for bad in (-2, 1.5, "3", True):
        with db.session() as s, pytest.raises(InvalidInput):
            budget.finish_episode(s, refused, milestone=bad, **figures)
    with db.session() as s:
        assert episodes.get_episode(s, refused).status.value == "recording"  # refused: nothing changed


def test_trials_keep_their_furthest_milestone(db):
    with db.session() as s:
        task = tasks.create_task(s, name="ms-eval-task", subtasks=["a"])
        exp_id = experiments.create_experiment(s, name="ms-eval", task_id=task.id, protocol=Protocol.RAC,
                                               round_budget=100, num_rounds=1).id
        ev = evaluations.create_evaluation(s, num_trials=3, experiment_id=exp_id)
        evaluations.add_trial(s, ev.id, seed=0, progress=0, success=False, length=10, milestone=-1)
        evaluations.add_trial(s, ev.id, seed=1, progress=3, success=True, length=10, milestone=13)
        evaluations.add_trial(s, ev.id, seed=2, progress=0, success=False, length=10)
        with pytest.raises(InvalidInput):
            evaluations.add_trial(s, ev.id, seed=3, progress=0, success=False, length=10, milestone=-5)
        ev_id = ev.id
    with db.session() as s:
        assert [t.milestone for t in evaluations.get_evaluation(s, ev_id).trials] == [-1, 13, None]
