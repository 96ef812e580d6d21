"""Messages about rounds name them the same way everywhere: ``round <index> (id <id>) of experiment <id>``."""

from __future__ import annotations

import pytest

from rac_core.errors import Conflict, NotFound
from rac_core.vocabulary import EpisodeMode, Protocol
from storage.repositories import budget, checkpoints, experiments, tasks


@pytest.fixture
def closed_round(sqlite_db):
    """Experiment with round 0 closed and round 1 collecting: ``(experiment id, round 0 id, round 1 id)``."""
    with sqlite_db.session() as s:
        task = tasks.create_task(s, name="t", subtasks=["a"])
        exp = experiments.create_experiment(s, name="e", task_id=task.id, protocol=Protocol.RAC, round_budget=100,
                                            num_rounds=2)
        r0 = budget.open_round(s, exp.id)
        budget.close_round(s, r0.id)
        r1 = budget.open_round(s, exp.id)
        return exp.id, r0.id, r1.id


def test_closed_round_messages_name_the_round_by_index_and_id(sqlite_db, closed_round):
    exp_id, r0, r1 = closed_round
    label = f"round 0 (id {r0}) of experiment {exp_id}"
    assert r0 != 0  # an id and an index that could be mistaken for each other are told apart
    with sqlite_db.session() as s, pytest.raises(Conflict) as err:
        budget.close_round(s, r0)
    assert str(err.value) == f"{label} is closed, not collecting"
    assert err.value.context == {"round_id": r0, "index": 0}
    with sqlite_db.session() as s, pytest.raises(Conflict) as err:
        budget.start_episode(s, r0, mode=EpisodeMode.DEMO)
    assert str(err.value) == f"{label} is closed: no episode may start in it"
    with sqlite_db.session() as s, pytest.raises(Conflict) as err:
        budget.open_round(s, exp_id)
    assert str(err.value).startswith(f"round 1 (id {r1}) of experiment {exp_id} is still collecting")
    with sqlite_db.session() as s, pytest.raises(Conflict) as err:
        budget.start_episode(s, r1, mode=EpisodeMode.DEMO)
    assert str(err.value).startswith(f"round 1 (id {r1}) of experiment {exp_id} (rac) takes modes")


def test_a_round_of_another_experiment_and_an_unknown_round_are_named_by_id(sqlite_db, closed_round):
    exp_id, r0, _ = closed_round
    with sqlite_db.session() as s:
        other = experiments.create_experiment(s, name="other", task_id=tasks.create_task(s, name="t2", subtasks=["a"]).id,
                                              protocol=Protocol.RAC, round_budget=10, num_rounds=1).id
    with sqlite_db.session() as s, pytest.raises(Conflict) as err:
        checkpoints.create_checkpoint(s, experiment_id=other, round_id=r0, path="c.pt")
    assert str(err.value) == f"round 0 (id {r0}) of experiment {exp_id} is not a round of experiment {other}"
    with sqlite_db.session() as s, pytest.raises(NotFound) as err:
        budget.close_round(s, 9999)
    assert str(err.value) == "no round has id 9999"
