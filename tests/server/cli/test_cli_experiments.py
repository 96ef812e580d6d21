"""`rac experiment create`, `rac round open|close|list` and `rac station create` on a real SQLite DB."""

from __future__ import annotations

import json

import pytest
from sqlalchemy import func, select

from storage.db import Database
from storage.models import Station, Task, User
from storage.repositories import stations, tasks


def _task(sqlite_url) -> int:
    db = Database(sqlite_url)
    try:
        with db.session() as session:
            return tasks.create_task(session, name="assembly", subtasks=["a", "b"]).id
    finally:
        db.dispose()


def test_a_newcomer_creates_an_experiment_and_walks_its_rounds(rac_cli, sqlite_url):
    task_id = _task(sqlite_url)
    made = rac_cli(["experiment", "create", "first", "--task", task_id, "--round-budget", 5000,
                    "--policy", "sim-cpu", "--steps", 300])
    assert made.exit_code == 0, made.output
    assert "created experiment 'first' (id 1)" in made.output
    assert "training sim-cpu, 300 steps" in made.output and "rac round open --experiment 1" in made.output

    recipe = rac_cli(["experiment", "create", "sized", "--task", task_id, "--round-budget", 5000, "--policy", "sim-cpu"])
    assert recipe.exit_code == 0 and "training sim-cpu, 64 epochs of its data (the preset's recipe)" in recipe.output

    opened = rac_cli(["round", "open", "--experiment", 1])
    assert opened.exit_code == 0, opened.output
    assert "opened round 0 (id 1) of experiment 1: collecting, budget 5000 frames" in opened.output
    again = rac_cli(["round", "open", "--experiment", 1])
    assert again.exit_code == 1 and "round 0 (id 1) of experiment 1 is still collecting" in again.output

    closed = rac_cli(["round", "close", "--experiment", 1, "--round", 0])
    assert closed.exit_code == 0, closed.output
    assert "closed round 0 (id 1) of experiment 1: charged 0 of 5000 frames; training job 1 queued" in closed.output
    assert rac_cli(["round", "open", "--experiment", 1, "--budget", 1200]).exit_code == 0

    listed = rac_cli(["round", "list", "--experiment", 1, "--json"])
    assert json.loads(listed.output) == [
        {"index": 0, "id": 1, "status": "closed", "budget": 5000, "charged": 0},
        {"index": 1, "id": 2, "status": "collecting", "budget": 1200, "charged": 0},
    ]
    table = rac_cli(["round", "list", "--experiment", 1]).output
    assert "collecting" in table and "1200" in table


def test_experiment_create_refuses_what_would_fail_later(rac_cli, sqlite_url):
    task_id = _task(sqlite_url)
    unknown_preset = rac_cli(["experiment", "create", "x", "--task", task_id, "--round-budget", 10, "--policy", "big"])
    assert unknown_preset.exit_code == 2 and "--policy must be one of paper, sim-small, sim-cpu, tiny" in unknown_preset.output
    not_json = rac_cli(["experiment", "create", "x", "--task", task_id, "--round-budget", 10, "--config", "{steps"])
    assert not_json.exit_code == 2 and "--config is not JSON" in not_json.output
    no_task = rac_cli(["experiment", "create", "x", "--task", 99, "--round-budget", 10])
    assert no_task.exit_code == 1 and "task 99 does not exist" in no_task.output


def test_station_create_with_its_operator(rac_cli, sqlite_url):
    assert rac_cli(["user", "create", "ana", "--role", "operator"]).exit_code == 0
    made = rac_cli(["station", "create", "bench-2", "--operator", "ana"])
    assert made.exit_code == 0, made.output
    assert "created station 'bench-2' (id 1, sim, operator 'ana')" in made.output
    db = Database(sqlite_url)
    try:
        with db.session() as session:
            assert stations.get_station(session, 1).operator_id is not None
    finally:
        db.dispose()
    taken = rac_cli(["station", "create", "bench-2"])
    assert taken.exit_code == 1 and "a station named 'bench-2' already exists" in taken.output


def test_experiment_create_takes_the_dagger_oracle_and_refuses_an_unknown_protocol(rac_cli, sqlite_url):
    task_id = _task(sqlite_url)
    made = rac_cli(["experiment", "create", "oracle", "--task", task_id, "--round-budget", 10, "--protocol", "dagger"])
    assert made.exit_code == 0, made.output
    assert "created experiment 'oracle' (id 1)" in made.output and "dagger" in made.output
    unknown = rac_cli(["experiment", "create", "x", "--task", task_id, "--round-budget", 10, "--protocol", "oracle"])
    assert unknown.exit_code == 2 and "dagger" in unknown.output  # the choices are listed
    db = Database(sqlite_url)
    try:
        with db.session() as session:
            from storage.repositories import experiments

            assert [e.name for e in experiments.list_experiments(session, offset=0, limit=10).items] == ["oracle"]
    finally:
        db.dispose()


def test_names_lose_a_bom_and_odd_whitespace_as_the_api_trims_them(rac_cli):
    # a name pasted from a file saved with a byte order mark, or typed with a no-break space
    made = rac_cli(["task", "create", "\ufeffassembly\u3000", "--subtasks", "\ufeffinsert, seat\u00a0"])
    assert made.exit_code == 0, made.output
    assert "created task 'assembly' (id 1): insert -> seat" in made.output
    blank = rac_cli(["user", "create", "\ufeff", "--role", "operator"])
    assert blank.exit_code == 1 and "name must hold a character other than whitespace" in blank.output


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["user", "create", "al\u200bice"], "name holds U+200B ZERO WIDTH SPACE, a format character"),
        (["station", "create", "\u2060"], "name holds U+2060 WORD JOINER"),
        (["task", "create", "assembly", "--subtasks", "insert,se\u00adat"], "subtasks[1] holds U+00AD SOFT HYPHEN"),
        (["user", "create", "\u202eadmin"], "name holds U+202E RIGHT-TO-LEFT OVERRIDE"),
        (["user", "create", "al\U000e0041ice"], "name holds U+E0041 TAG LATIN CAPITAL LETTER A, a format character"),
        (["station", "create", "sim\U000e0041"], "name holds U+E0041 TAG LATIN CAPITAL LETTER A"),
    ],
)
def test_a_name_with_a_format_character_is_refused_in_one_line_as_the_api_refuses_it(rac_cli, sqlite_url, args,
                                                                                      words):
    refused = rac_cli(args)
    assert refused.exit_code == 1, refused.output
    assert words in refused.output and len(refused.output.strip().splitlines()) == 1, refused.output
    db = Database(sqlite_url)
    try:
        with db.session() as session:
            assert [session.scalar(select(func.count()).select_from(m)) for m in (User, Station, Task)] == [0, 0, 0]
    finally:
        db.dispose()
