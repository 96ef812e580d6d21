"""Every repository function that stores a name refuses what the API refuses (rac_core.text's rule):
blank, or holding a control or format character such as U+200B. So the CLI, the study runner and
any other caller of the repositories make no name that the API would have turned away."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from rac_core.errors import InvalidInput
from rac_core.vocabulary import Protocol, Role
from storage.db import Database
from storage.repositories import experiments, stations, studies, tasks, users


def _task(s, name: str) -> object:
    return tasks.create_task(s, name=name, subtasks=["reach"])


def _subtask(s, name: str) -> object:
    return tasks.create_task(s, name="assembly", subtasks=["reach", name])


def _rename_task(s, name: str) -> object:
    return tasks.update_task(s, tasks.create_task(s, name="assembly", subtasks=["reach"]).id, name=name)


def _experiment(s, name: str) -> object:
    task = tasks.create_task(s, name="assembly", subtasks=["reach"]).id
    return experiments.create_experiment(s, name=name, task_id=task, protocol=Protocol.RAC, round_budget=10,
                                         num_rounds=1)


def _rename_experiment(s, name: str) -> object:
    return experiments.update_experiment(s, _experiment(s, "exp").id, name=name)


STORES_A_NAME: dict[str, tuple[Callable[..., object], str]] = {
    "user": (lambda s, name: users.create_user(s, name=name, role=Role.OPERATOR), "name"),
    "station": (lambda s, name: stations.create_station(s, name=name), "name"),
    "task": (_task, "name"),
    "sub-task": (_subtask, "subtasks[1]"),
    "task rename": (_rename_task, "name"),
    "experiment": (_experiment, "name"),
    "experiment rename": (_rename_experiment, "name"),
    "study report": (lambda s, name: studies.upsert_report(s, name, {}, complete=False), "name"),
}


@pytest.mark.parametrize("what", STORES_A_NAME)
@pytest.mark.parametrize(
    ("name", "words"),
    [
        ("al\u200bice", "holds U+200B ZERO WIDTH SPACE, a format character"),
        ("\u200b", "holds U+200B ZERO WIDTH SPACE"),
        ("a\ufeffb", "holds U+FEFF"),
        ("\u2066x\u2069", "holds U+2066 LEFT-TO-RIGHT ISOLATE"),
        ("a\tb", "holds U+0009, a control character"),
        ("\ufeff\u3000", "must hold a character other than whitespace"),
    ],
)
def test_a_name_the_api_refuses_is_refused_and_nothing_is_stored(sqlite_db: Database, what, name, words):
    store, field = STORES_A_NAME[what]
    with pytest.raises(InvalidInput) as refused, sqlite_db.session() as s:
        store(s, name)
    assert refused.value.message.startswith(f"{field} {words}"), refused.value.message
    assert refused.value.context == {"field": field}
    with sqlite_db.session() as s:  # the transaction rolled back: nothing of it is left
        assert tasks.list_tasks(s, offset=0, limit=10).total == 0
        assert users.list_users(s, offset=0, limit=10).total == 0
        assert stations.list_stations(s, offset=0, limit=10).total == 0


@pytest.mark.parametrize("what", STORES_A_NAME)
def test_a_name_with_a_word_space_or_a_character_past_the_plane_is_stored(sqlite_db: Database, what):
    store, _ = STORES_A_NAME[what]
    with sqlite_db.session() as s:
        store(s, "shirt hanging \U0001f916")
