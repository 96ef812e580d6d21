"""Shared fixtures: migrated SQLite and PostgreSQL databases built through the app's own code."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator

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


@pytest.fixture
def sqlite_url(tmp_path) -> str:
    """A migrated, empty SQLite database file."""
    url = f"sqlite:///{tmp_path / 'rac.db'}"
    migrate.upgrade(url)
    return url


@pytest.fixture
def postgres_url() -> Iterator[str]:
    """A freshly created, migrated PostgreSQL database, dropped afterwards."""
    admin = _postgres_admin_url()
    if not admin:
        pytest.skip(f"{POSTGRES_URL_ENV} is not set (CI sets it; .ci/run shows the value)")
    name = f"rac_test_{uuid.uuid4().hex[:12]}"
    admin_engine = create_engine(admin, isolation_level="AUTOCOMMIT")
    with admin_engine.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(admin).set(database=name).render_as_string(hide_password=False)
    try:
        migrate.upgrade(url)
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
