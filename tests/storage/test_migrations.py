"""Migrations: upgrade an empty SQLite / PostgreSQL DB to head, then `rac db check` finds no difference."""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import Column, Integer, MetaData, create_engine, inspect, text
from sqlalchemy.engine import make_url
from typer.testing import CliRunner

from server.cli import db as db_cli
from storage import migrate
from storage.models import Base

runner = CliRunner()


@pytest.fixture
def empty_sqlite_url(tmp_path) -> str:
    """A SQLite file that does not exist yet (nothing migrated)."""
    return f"sqlite:///{tmp_path / 'fresh.db'}"


@pytest.fixture
def empty_postgres_url() -> Iterator[str]:
    """A freshly created PostgreSQL database with no tables, dropped afterwards."""
    admin = os.environ.get("RAC_TEST_POSTGRES_URL")
    if not admin:
        pytest.skip("RAC_TEST_POSTGRES_URL is not set (CI sets it; .ci/run shows the value)")
    name = f"rac_mig_{uuid.uuid4().hex[:12]}"
    engine = create_engine(admin, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield make_url(admin).set(database=name).render_as_string(hide_password=False)
    finally:
        with engine.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        engine.dispose()


@pytest.fixture(params=["sqlite", "postgres"])
def empty_url(request) -> str:
    """An empty database on each backend in turn."""
    return request.getfixturevalue(f"empty_{request.param}_url")


def _db(*args: str):
    return runner.invoke(db_cli.app, list(args))


def test_upgrade_empty_database_then_check_reports_no_difference(empty_url):
    before = _db("check", "--database-url", empty_url)
    assert before.exit_code == 1 and "rac db upgrade" in before.output

    result = _db("upgrade", "--database-url", empty_url)
    assert result.exit_code == 0, result.output
    head = migrate.head_revision()
    assert f"-> {head}" in result.output

    current = _db("current", "--database-url", empty_url)
    assert current.exit_code == 0 and f"current: {head}" in current.output and "up to date" in current.output

    check = _db("check", "--database-url", empty_url)
    assert check.exit_code == 0, check.output
    assert "no difference" in check.output

    engine = create_engine(empty_url)
    try:
        tables = set(inspect(engine).get_table_names())
    finally:
        engine.dispose()
    assert set(Base.metadata.tables) <= tables


def test_check_fails_listing_a_column_added_by_hand(empty_url):
    assert _db("upgrade", "--database-url", empty_url).exit_code == 0
    engine = create_engine(empty_url)
    try:
        with engine.begin() as conn:
            conn.execute(text("ALTER TABLE episodes ADD COLUMN colour VARCHAR(16)"))
            conn.execute(text("CREATE TABLE stray_notes (id INTEGER PRIMARY KEY)"))
    finally:
        engine.dispose()
    result = _db("check", "--database-url", empty_url)
    assert result.exit_code == 1
    assert "disagree" in result.output
    assert "colour" in result.output and "stray_notes" in result.output


def test_check_fails_when_a_model_has_a_column_no_migration_creates(sqlite_url, monkeypatch):
    diverging = MetaData(naming_convention=Base.metadata.naming_convention)
    for table in Base.metadata.sorted_tables:
        table.to_metadata(diverging)
    diverging.tables["stations"].append_column(Column("rack_slot", Integer, nullable=True))
    # migrations/env.py compares against Base.metadata: point it at the diverging copy.
    monkeypatch.setattr(Base, "metadata", diverging)
    result = _db("check", "--database-url", sqlite_url)
    assert result.exit_code == 1
    assert "add_column" in result.output and "rack_slot" in result.output
    monkeypatch.undo()
    assert _db("check", "--database-url", sqlite_url).exit_code == 0


def test_default_url_comes_from_settings(tmp_path, monkeypatch):
    from server import settings as settings_module

    monkeypatch.setenv("RAC_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.delenv("RAC_DATABASE_URL", raising=False)
    settings_module.get_settings.cache_clear()
    try:
        assert _db("upgrade").exit_code == 0
        assert (tmp_path / "data" / "rac.db").exists()
        assert _db("check").exit_code == 0
    finally:
        settings_module.get_settings.cache_clear()


def test_every_db_command_has_help():
    for sub in ("upgrade", "current", "check", "recover"):
        result = _db(sub, "--help")
        assert result.exit_code == 0 and "--database-url" in result.output


def test_installed_rac_command_runs_check(sqlite_url):
    rac = Path(sys.executable).parent / "rac"
    done = subprocess.run(
        [str(rac), "db", "check", "--database-url", sqlite_url], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "no difference" in done.stdout


def test_unreachable_database_is_a_one_line_error_not_a_traceback(tmp_path):
    url = "postgresql+psycopg://rac:hunter2@127.0.0.1:1/nowhere"  # nothing listens on port 1
    for sub in ("current", "check", "upgrade"):
        result = _db(sub, "--database-url", url)
        assert result.exit_code == 2, result.output
        assert "cannot use database" in result.output and "hunter2" not in result.output
        assert "Traceback" not in result.output


def test_0003_adds_nullable_milestone_columns_and_downgrades(empty_sqlite_url):
    from alembic import command

    migrate.upgrade(empty_sqlite_url, "0002")
    engine = create_engine(empty_sqlite_url)
    try:
        with engine.begin() as conn:  # an evaluation and a trial recorded before milestones existed
            conn.execute(text("INSERT INTO evaluations (num_trials, seed, status, summary, created_at) "
                              "VALUES (1, 0, 'complete', '{}', '2026-01-01 00:00:00')"))
            conn.execute(text("INSERT INTO evaluation_trials (evaluation_id, seed, progress, success, recoveries, "
                              "length) VALUES (1, 0, 1, 0, 0, 10)"))
        migrate.upgrade(empty_sqlite_url)
        for table in ("episodes", "evaluation_trials"):
            cols = {c["name"]: c for c in inspect(engine).get_columns(table)}
            assert cols["milestone"]["nullable"], table
        with engine.connect() as conn:
            assert conn.execute(text("SELECT milestone FROM evaluation_trials")).scalar_one() is None
        command.downgrade(migrate.alembic_config(empty_sqlite_url), "0002")
        for table in ("episodes", "evaluation_trials"):
            assert "milestone" not in {c["name"] for c in inspect(engine).get_columns(table)}, table
        with engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM evaluation_trials")).scalar_one() == 1
    finally:
        engine.dispose()


def test_0007_admits_protocol_dagger_and_keeps_every_row_that_references_experiments(empty_url):
    from alembic import command

    migrate.upgrade(empty_url, "0006")
    engine = create_engine(empty_url)
    try:
        with engine.begin() as conn:  # an experiment with a round, recorded before dagger existed
            conn.execute(text("INSERT INTO tasks (name, description, subtasks, created_at) "
                              "VALUES ('t', '', '[]', '2026-01-01')"))
            conn.execute(text("INSERT INTO experiments (name, task_id, protocol, round_budget, num_rounds, config, "
                              "status, created_at) VALUES ('e', 1, 'rac', 10, 1, '{}', 'active', '2026-01-01')"))
            conn.execute(text("INSERT INTO rounds (experiment_id, \"index\", status, budget, charged, opened_at) "
                              "VALUES (1, 0, 'collecting', 10, 0, '2026-01-01')"))
        dagger = text("INSERT INTO experiments (name, task_id, protocol, round_budget, num_rounds, config, status, "
                      "created_at) VALUES ('d', 1, 'dagger', 10, 1, '{}', 'active', '2026-01-01')")
        with pytest.raises(Exception, match="(?i)check"), engine.begin() as conn:
            conn.execute(dagger)  # 0006's CHECK refuses the new protocol
        migrate.upgrade(empty_url)
        with engine.begin() as conn:
            conn.execute(dagger)
            # SQLite rebuilt the table: the round that references it survived (no cascade on the drop)
            assert conn.execute(text("SELECT count(*) FROM rounds")).scalar_one() == 1
            assert conn.execute(text("SELECT count(*) FROM experiments")).scalar_one() == 2
            conn.execute(text("DELETE FROM experiments WHERE protocol = 'dagger'"))
        command.downgrade(migrate.alembic_config(empty_url), "0006")
        with engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM rounds")).scalar_one() == 1
    finally:
        engine.dispose()
    assert _db("upgrade", "--database-url", empty_url).exit_code == 0
    assert _db("check", "--database-url", empty_url).exit_code == 0
