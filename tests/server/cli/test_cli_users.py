"""`rac user create` and `rac token create`: the printed token authenticates against the API."""

from __future__ import annotations

import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from rac_app.cli import app as rac
from storage.models import ApiToken
from tests.server.conftest import Api


@pytest.fixture
def env(tmp_path, monkeypatch, sqlite_url):
    """Point the CLI at the test app's database and data dir."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("RAC_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("RAC_DATABASE_URL", sqlite_url)
    monkeypatch.delenv("RAC_HOST", raising=False)
    return tmp_path


def test_user_and_token_created_from_the_shell_work_on_the_api(env, app, api_db):
    runner = CliRunner()
    made = runner.invoke(rac, ["user", "create", "alice", "--role", "supervisor"])
    assert made.exit_code == 0, made.output
    assert "created user 'alice'" in made.stderr and "supervisor" in made.stderr

    token_run = runner.invoke(rac, ["token", "create", "alice", "--name", "laptop"])
    assert token_run.exit_code == 0, token_run.output
    token = token_run.stdout.strip()
    assert token.startswith("rac_") and len(token.splitlines()) == 1
    assert "shown only now" in token_run.stderr

    me = Api(app, token).get("/users/me").json()
    assert (me["name"], me["role"]) == ("alice", "supervisor")
    with api_db.session() as s:
        row = s.scalars(select(ApiToken)).one()
        assert row.name == "laptop" and token not in row.token_hash

    again = runner.invoke(rac, ["token", "create", "alice"])
    assert again.exit_code == 0 and again.stdout.strip() != token


def test_cli_errors_are_clean_messages(env):
    runner = CliRunner()
    assert runner.invoke(rac, ["user", "create", "bob"]).exit_code == 0
    dup = runner.invoke(rac, ["user", "create", "bob", "--role", "admin"])
    assert dup.exit_code == 1 and "already exists" in dup.stderr
    bad_role = runner.invoke(rac, ["user", "create", "carl", "--role", "root"])
    assert bad_role.exit_code == 2
    missing = runner.invoke(rac, ["token", "create", "nobody"])
    assert missing.exit_code == 1 and "does not exist" in missing.stderr and missing.stdout == ""
    for result in (dup, missing):
        assert result.exception is None or isinstance(result.exception, SystemExit)


@pytest.mark.parametrize("args", [["serve"], ["user", "create"], ["token", "create"]])
def test_help_on_each_command(args):
    result = CliRunner().invoke(rac, [*args, "--help"])
    assert result.exit_code == 0 and "Usage" in result.output
