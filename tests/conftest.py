"""Shared fixtures: migrated SQLite and PostgreSQL databases built through the app's own code."""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from storage import migrate
from storage.db import Database

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# One OpenMP thread for torch (and numpy's BLAS) in the suite and in every process it starts: the
# suite's models are tiny, and on a 2-core machine whose other core is busy a second intra-op
# thread makes each step wait for it: the 6 training steps of tests/webui/history.py took 10 s
# with two threads beside a busy core and 0.3 s with one. Set before anything imports torch (it
# reads the variable once, at import); a value already in the environment is kept.
os.environ.setdefault("OMP_NUM_THREADS", "1")

POSTGRES_URL_ENV = "RAC_TEST_POSTGRES_URL"


def can_raise_thread_priority() -> bool:
    """Whether a thread here may lower its own nice level (CAP_SYS_NICE, or a permissive RLIMIT_NICE)."""
    import threading

    result = []

    def probe():
        tid = threading.get_native_id()
        try:
            os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) - 1)
            result.append(True)
        except OSError:
            result.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return result[0]


def _postgres_admin_url() -> str | None:
    return os.environ.get(POSTGRES_URL_ENV)


@pytest.fixture(scope="session")
def migrated_sqlite_template(tmp_path_factory) -> Path:
    """A SQLite file migrated to head once per session; ``sqlite_url`` hands out copies of it.

    Migrating costs about 0.1 s of CPU, copying the 200 kB file a few ms, and about 540 tests take
    a migrated database. What the migrations themselves do from an empty database is tested in
    tests/storage/test_migrations.py, on databases of its own.
    """
    path = tmp_path_factory.mktemp("migrated-template") / "rac.db"
    migrate.upgrade(f"sqlite:///{path}")
    # WAL mode: the migration's engine is disposed, so everything is checkpointed into the main
    # file and the sidecars are gone; a copy of the main file alone is then the whole database
    leftovers = [p.name for p in path.parent.iterdir() if p != path]
    assert not leftovers, f"the migrated template left {leftovers} beside it; a copy of rac.db would miss them"
    return path


@pytest.fixture
def sqlite_url(tmp_path, migrated_sqlite_template) -> str:
    """A migrated, empty SQLite database file (a copy of the session's migrated template)."""
    path = tmp_path / "rac.db"
    shutil.copyfile(migrated_sqlite_template, path)
    return f"sqlite:///{path}"


@pytest.fixture(scope="session")
def migrated_postgres_template() -> Iterator[tuple[str, str]]:
    """(admin URL, name) of a PostgreSQL database migrated to head once per session, dropped at its
    end; ``postgres_url`` creates each test's database from it (``CREATE DATABASE ... TEMPLATE``)."""
    admin = _postgres_admin_url()
    if not admin:
        pytest.skip(f"{POSTGRES_URL_ENV} is not set (CI sets it; .ci/run shows the value)")
    name = f"rac_test_template_{uuid.uuid4().hex[:12]}"
    admin_engine = create_engine(admin, isolation_level="AUTOCOMMIT")
    try:
        with admin_engine.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
        try:
            migrate.upgrade(make_url(admin).set(database=name).render_as_string(hide_password=False))
            # a template must have no connection while a database is created from it: none may come
            with admin_engine.connect() as conn:
                conn.execute(text(f'ALTER DATABASE "{name}" WITH ALLOW_CONNECTIONS false'))
            yield admin, name
        finally:
            with admin_engine.connect() as conn:
                conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    finally:
        admin_engine.dispose()


@pytest.fixture
def postgres_url(migrated_postgres_template) -> Iterator[str]:
    """A freshly created, migrated PostgreSQL database (a copy of the session's template), dropped afterwards."""
    admin, template = migrated_postgres_template
    name = f"rac_test_{uuid.uuid4().hex[:12]}"
    admin_engine = create_engine(admin, isolation_level="AUTOCOMMIT")
    with admin_engine.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}" TEMPLATE "{template}"'))
    url = make_url(admin).set(database=name).render_as_string(hide_password=False)
    try:
        yield url
    finally:
        with admin_engine.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin_engine.dispose()


@pytest.fixture(params=["sqlite", "postgres"])
def db_url(request) -> str:
    """A migrated database on each backend in turn."""
    return request.getfixturevalue(f"{request.param}_url")


@pytest.fixture
def db(db_url) -> Iterator[Database]:
    """A Database handle on each backend in turn."""
    database = Database(db_url)
    try:
        yield database
    finally:
        database.dispose()


@pytest.fixture
def sqlite_db(sqlite_url) -> Iterator[Database]:
    """A Database handle on SQLite only (fast tests that do not depend on the backend)."""
    database = Database(sqlite_url)
    try:
        yield database
    finally:
        database.dispose()
