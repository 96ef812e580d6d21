"""Budget accounting through the repositories, on SQLite and PostgreSQL."""

from __future__ import annotations

import pytest

from rac_core.errors import Conflict
from rac_core.vocabulary import EpisodeMode, Outcome, Protocol, RoundStatus
from storage.models import Experiment, Task
from storage.repositories import budget


def _experiment(session, *, protocol=Protocol.RAC, round_budget=1000, num_rounds=3) -> Experiment:
    task = Task(name=f"t-{protocol}", subtasks=["a", "b", "c"])
    session.add(task)
    session.flush()
    exp = Experiment(name=f"e-{protocol}", task_id=task.id, protocol=protocol, round_budget=round_budget, num_rounds=num_rounds)
    session.add(exp)
    session.flush()
    return exp


def _finish(session, episode_id, *, length, human, intervened, outcome):
    return budget.finish_episode(
        session, episode_id, outcome=outcome, progress=1, length=length, human_frames=human, intervened=intervened
    )


def test_paper_examples_charge_exactly(db):
    with db.session() as s:
        exp = _experiment(s)
        r0 = budget.open_round(s, exp.id)
        budget.close_round(s, r0.id)
        r1 = budget.open_round(s, exp.id)
        e1 = budget.start_episode(s, r1.id, mode=EpisodeMode.INTERVENTION)
        e2 = budget.start_episode(s, r1.id, mode=EpisodeMode.INTERVENTION)
        e3 = budget.start_episode(s, r1.id, mode=EpisodeMode.INTERVENTION)
        r1_id = r1.id
        ids = (e1.id, e2.id, e3.id)
    with db.session() as s:
        _, entry = _finish(s, ids[0], length=300, human=120, intervened=True, outcome=Outcome.SUCCESS)
        assert entry is not None and entry.frames == 300
        _, entry = _finish(s, ids[1], length=400, human=0, intervened=False, outcome=Outcome.SUCCESS)
        assert entry is None
        _, entry = _finish(s, ids[2], length=250, human=0, intervened=False, outcome=Outcome.FAILURE)
        assert entry is None
    with db.session() as s:
        summary = budget.budget_summary(s, r1_id)
        assert summary.charged == 300 and summary.remaining == 700 and summary.charged_episodes == 1
        assert budget.ledger_total(s, r1_id) == 300


def test_finishing_twice_charges_once(db):
    with db.session() as s:
        exp = _experiment(s, protocol=Protocol.BATCHED_DEMOS)
        r0 = budget.open_round(s, exp.id)
        ep = budget.start_episode(s, r0.id, mode=EpisodeMode.DEMO)
        r0_id, ep_id = r0.id, ep.id
    for _ in range(2):
        with db.session() as s:
            _finish(s, ep_id, length=200, human=200, intervened=False, outcome=Outcome.SUCCESS)
    with db.session() as s:
        assert budget.budget_summary(s, r0_id).charged == 200
        with pytest.raises(Conflict):
            _finish(s, ep_id, length=201, human=201, intervened=False, outcome=Outcome.SUCCESS)


def test_reaching_budget_closes_round_and_running_episodes_still_charge(db):
    with db.session() as s:
        exp = _experiment(s, round_budget=500)
        r0 = budget.open_round(s, exp.id)
        a = budget.start_episode(s, r0.id, mode=EpisodeMode.DEMO)
        b = budget.start_episode(s, r0.id, mode=EpisodeMode.DEMO)
        r0_id, a_id, b_id = r0.id, a.id, b.id
    with db.session() as s:
        _finish(s, a_id, length=520, human=520, intervened=False, outcome=Outcome.SUCCESS)
        assert budget.get_round(s, r0_id).status == RoundStatus.CLOSED
    with db.session() as s, pytest.raises(Conflict):
        budget.start_episode(s, r0_id, mode=EpisodeMode.DEMO)
    with db.session() as s:
        _finish(s, b_id, length=100, human=100, intervened=False, outcome=Outcome.SUCCESS)
        summary = budget.budget_summary(s, r0_id)
        assert summary.charged == 620 and summary.overspend == 120 and summary.remaining == 0


def test_round_rules(db):
    with db.session() as s:
        exp = _experiment(s, num_rounds=1)
        r0 = budget.open_round(s, exp.id)
        with pytest.raises(Conflict):
            budget.open_round(s, exp.id)  # round 0 still collecting
        with pytest.raises(Conflict):
            budget.start_episode(s, r0.id, mode=EpisodeMode.INTERVENTION)  # round 0 takes demos
        budget.close_round(s, r0.id)
        with pytest.raises(Conflict):
            budget.close_round(s, r0.id)
        r1 = budget.open_round(s, exp.id)
        assert r1.index == 1 and r1.budget == 1000
        budget.close_round(s, r1.id)
        with pytest.raises(Conflict):
            budget.open_round(s, exp.id)  # K=1 rounds after round 0


def test_closing_a_round_queues_its_training_job_once(db):
    from rac_core.vocabulary import JobStatus
    from storage.models import TrainingJob

    with db.session() as s:
        exp = _experiment(s, round_budget=100)
        r0 = budget.open_round(s, exp.id)
        ep = budget.start_episode(s, r0.id, mode=EpisodeMode.DEMO)
        _finish(s, ep.id, length=150, human=150, intervened=False, outcome=Outcome.SUCCESS)  # closes r0
        r0_id = r0.id
        r1 = budget.open_round(s, exp.id)
        budget.close_round(s, r1.id)
        r1_id = r1.id
    with db.session() as s:
        jobs = s.query(TrainingJob).order_by(TrainingJob.id).all()
        assert [(j.round_id, j.status) for j in jobs] == [(r0_id, JobStatus.QUEUED), (r1_id, JobStatus.QUEUED)]


def test_training_moves_a_closed_round_to_training_then_trained_and_nothing_else(db):
    with db.session() as s:
        exp = _experiment(s)
        rnd = budget.open_round(s, exp.id)
        collecting = rnd.id
        assert budget.mark_training(s, collecting).status == RoundStatus.COLLECTING  # not closed: stays
        assert budget.mark_trained(s, collecting).status == RoundStatus.COLLECTING
        budget.close_round(s, collecting)
        assert budget.mark_training(s, collecting).status == RoundStatus.TRAINING
        assert budget.mark_trained(s, collecting).status == RoundStatus.TRAINED
        assert budget.mark_training(s, collecting).status == RoundStatus.TRAINED  # trained again: stays trained
        assert budget.mark_training(s, 10**6) is None and budget.mark_trained(s, 10**6) is None
    with db.session() as s:
        assert budget.get_round(s, collecting).status == RoundStatus.TRAINED


def test_a_round_trained_straight_from_closed_is_trained(db):
    with db.session() as s:
        exp = _experiment(s)
        rnd = budget.open_round(s, exp.id)
        budget.close_round(s, rnd.id)
        assert budget.mark_trained(s, rnd.id).status == RoundStatus.TRAINED
