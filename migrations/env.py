"""Alembic environment: runs migrations on the connection or URL handed over by ``storage.migrate``."""

from __future__ import annotations

from alembic import context

from storage.db import make_engine
from storage.models import Base

config = context.config
target_metadata = Base.metadata


def _pragma(connection, pragma: str) -> list:  # type: ignore[no-untyped-def]
    """Run a PRAGMA on the driver's connection, outside any transaction (SQLite ignores
    ``foreign_keys`` inside one, and a SQLAlchemy execute would begin one)."""
    if connection.in_transaction():
        raise RuntimeError(f"PRAGMA {pragma} needs a connection outside a transaction")
    return connection.connection.driver_connection.execute(f"PRAGMA {pragma}").fetchall()


def _run(connection) -> None:  # type: ignore[no-untyped-def]
    sqlite = connection.dialect.name == "sqlite"
    if sqlite:
        # A batch migration rebuilds a SQLite table (copy, drop, rename); with foreign keys enforced
        # the drop would first delete (cascade) every row that references the table. SQLite's own
        # procedure for a table rebuild: foreign keys off before the transaction, checked at its end.
        _pragma(connection, "foreign_keys=OFF")
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()
        if sqlite:  # inside the transaction: a broken reference rolls the migration back
            broken = connection.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
            if broken:
                raise RuntimeError(f"the migration left rows whose foreign keys point nowhere: {broken[:5]}")
    if sqlite and not connection.in_transaction():
        _pragma(connection, "foreign_keys=ON")


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    engine = make_engine(config.get_main_option("sqlalchemy.url"))
    try:
        with engine.connect() as connection:
            _run(connection)
    finally:
        engine.dispose()


if context.is_offline_mode():
    context.configure(url=config.get_main_option("sqlalchemy.url"), target_metadata=target_metadata, literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()
else:
    run_migrations_online()
