"""The operator's way in from the shell: a task, a station's operator, tokens listed and revoked,
and an experiment whose training would not run refused when it is created."""

from __future__ import annotations

import json
import re

from server.api.auth import hash_token
from storage.db import Database
from storage.models import Experiment
from storage.repositories import stations, tasks, users


def _one_error(result) -> str:
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


def test_station_assign_gives_the_console_station_its_operator(rac_cli, sqlite_url):
    db = Database(sqlite_url)
    with db.session() as s:  # what `rac serve` creates
        station_id = stations.create_station(s, name="sim-1", backend="sim").id
    assert rac_cli(["user", "create", "ana", "--role", "operator"]).exit_code == 0
    done = rac_cli(["station", "assign", "sim-1", "--operator", "ana"])
    assert done.exit_code == 0, done.output
    assert "station 'sim-1' (id 1) now has operator 'ana' (operator)" in done.output
    with db.session() as s:
        ana = users.get_user_by_name(s, "ana").id
        assert stations.is_station_operator(s, station_id, ana)
    again = rac_cli(["station", "create", "sim-1", "--operator", "ana"])  # what the README said before
    assert again.exit_code == 1 and "already exists" in again.output
    assert "no station is named 'sim-9'" in _one_error(rac_cli(["station", "assign", "sim-9", "--operator", "ana"]))
    nobody = rac_cli(["station", "assign", "sim-1", "--operator", "bob"])
    assert nobody.exit_code == 1 and "bob" in _one_error(nobody)
    neither = rac_cli(["station", "assign", "sim-1"])
    assert neither.exit_code == 2 and "--operator USER or --unassign" in _one_error(neither)
    with db.session() as s:
        assert stations.is_station_operator(s, station_id, ana)  # the refusals changed nothing
    off = rac_cli(["station", "assign", str(station_id), "--unassign"])
    assert off.exit_code == 0 and "now has no operator" in off.output
    with db.session() as s:
        assert stations.get_station(s, station_id).operator_id is None
    db.dispose()


def test_task_create_replaces_the_curl(rac_cli, sqlite_url):
    made = rac_cli(["task", "create", "bimanual-assembly", "--subtasks", "insert_block, seat_cap,place_on_platform"])
    assert made.exit_code == 0, made.output
    assert "created task 'bimanual-assembly' (id 1): insert_block -> seat_cap -> place_on_platform" in made.output
    assert "rac experiment create NAME --task 1" in made.output
    twice = rac_cli(["task", "create", "other", "--subtasks", "a,a"])
    assert twice.exit_code == 1 and _one_error(twice)
    taken = rac_cli(["task", "create", "bimanual-assembly", "--subtasks", "a"])
    assert taken.exit_code == 1 and "bimanual-assembly" in _one_error(taken)
    db = Database(sqlite_url)
    with db.session() as s:
        listed = tasks.list_tasks(s).items
        assert [(t.name, t.subtasks) for t in listed] == [("bimanual-assembly",
                                                           ["insert_block", "seat_cap", "place_on_platform"])]
    db.dispose()


def test_tokens_are_listed_without_their_secret_and_revoked(rac_cli, sqlite_url):
    assert rac_cli(["user", "create", "ana", "--role", "operator"]).exit_code == 0
    made = rac_cli(["token", "create", "ana", "--name", "laptop"])
    assert made.exit_code == 0
    secret = re.search(r"(?m)^(rac_[\w-]{20,})$", made.output).group(1)
    listed = rac_cli(["token", "list", "ana"])
    assert listed.exit_code == 0, listed.output
    assert "laptop" in listed.output and "tokens of 'ana' (operator)" in listed.output
    assert secret not in listed.output and hash_token(secret) not in listed.output
    db = Database(sqlite_url)
    with db.session() as s:
        (token,) = users.list_tokens(s, users.get_user_by_name(s, "ana").id).items
        token_id = token.id
        assert users.find_active_token(s, hash_token(secret)) is not None
    revoked = rac_cli(["token", "revoke", token_id])
    assert revoked.exit_code == 0 and f"revoked token {token_id} of 'ana'" in revoked.output
    with db.session() as s:
        assert users.find_active_token(s, hash_token(secret)) is None  # it no longer signs anyone in
    assert "already revoked" in _one_error(rac_cli(["token", "revoke", token_id]))
    row = next(line for line in rac_cli(["token", "list", "ana"]).output.splitlines() if "laptop" in line)
    assert row.split("│")[-2].strip() != "no"  # its revoked column carries when
    db.dispose()


def test_the_consoles_sign_in_hint_names_a_command_that_exists(rac_cli):
    from webui.console.sessions import TOKEN_HINT

    command = re.search(r"`rac ([^`]+)`", TOKEN_HINT).group(1).split()
    words = [w for w in command if w.isidentifier() or w.replace("-", "").isalpha()]
    words = [w for w in words if not w.isupper()]  # YOUR_NAME is the argument
    assert words == ["token", "create"]
    shown = rac_cli([*words, "--help"])
    assert shown.exit_code == 0 and "Create an API token" in shown.output


BAD_TRAINING = {
    "policy": ({"policy": "nope"}, "unknown policy config 'nope'"),
    "steps": ({"steps": 2**70}, "config.training.steps must be a number in [0, 1e+08]"),
    "lr": ({"lr": 1e308}, "config.training.lr must be a number in [0, 1]"),
    "unknown key": ({"batch": 64}, "unknown training config keys: ['batch']"),
    "override": ({"policy": "sim-cpu", "policy_overrides": {"chunk": 0}}, "config.training"),
}


def test_an_experiment_whose_training_would_not_run_is_refused_at_creation(supervisor, world, api_db):
    task_id = world.task()
    before = _experiments(api_db)
    for name, (training, message) in BAD_TRAINING.items():
        r = supervisor.post("/experiments", json={"name": f"bad-{name}", "task_id": task_id, "protocol": "rac",
                                                  "round_budget": 100, "num_rounds": 1,
                                                  "config": {"training": training}})
        assert r.status_code == 422, (name, r.text)
        assert message in r.json()["message"], (name, r.json()["message"])
    assert _experiments(api_db) == before
    good = supervisor.post("/experiments", json={"name": "good", "task_id": task_id, "protocol": "rac",
                                                 "round_budget": 100, "num_rounds": 1,
                                                 "config": {"training": {"policy": "sim-cpu", "steps": 300,
                                                                         "lr": 1e-3, "lr_schedule": "cosine"}}})
    assert good.status_code == 201, good.text
    patched = supervisor.patch(f"/experiments/{good.json()['id']}", json={"config": {"training": {"lr": 1e308}}})
    assert patched.status_code == 422 and "config.training.lr" in patched.json()["message"]


def test_rac_experiment_create_refuses_the_same_in_one_line(rac_cli, sqlite_url):
    db = Database(sqlite_url)
    with db.session() as s:
        task_id = tasks.create_task(s, name="t", subtasks=["a"]).id
    for training, message in BAD_TRAINING.values():
        r = rac_cli(["experiment", "create", "x", "--task", task_id, "--round-budget", 10,
                     "--config", json.dumps({"training": training})])
        assert r.exit_code == 2 and message in _one_error(r), r.output
    with db.session() as s:
        assert s.query(Experiment).count() == 0
    db.dispose()


def _experiments(db: Database) -> int:
    with db.session() as s:
        return s.query(Experiment).count()
