"""What ``rac serve`` does before it serves: settings, migrating the embedded database, crash recovery.

The command itself is in ``rac_app.cli`` (it starts the console too, which the server does not know).
"""

from __future__ import annotations

from typing import Any

import typer
from pydantic import ValidationError
from rich.console import Console

from server.settings import Settings

err = Console(stderr=True, highlight=False, soft_wrap=True)


def load_settings(**overrides: Any) -> Settings:
    """Settings from the environment with command-line overrides; a clean message and exit 2 if invalid."""
    try:
        return Settings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        for error in exc.errors():
            where = ".".join(str(p) for p in error.get("loc", ())) or "settings"
            message = str(error.get("msg", "invalid")).removeprefix("Value error, ")
            err.print(f"[red]error:[/red] {message}" if where == "settings" else f"[red]error:[/red] {where}: {message}")
        raise typer.Exit(2) from None


def prepare_database(settings: Settings) -> None:
    """Bring the embedded SQLite database to the newest schema; on PostgreSQL only check it is there.

    Shared PostgreSQL databases are migrated on purpose, with ``rac db upgrade``, not by
    whichever server starts first.
    """
    from storage import migrate
    from storage.db import is_sqlite

    url = settings.resolved_database_url
    if is_sqlite(url):
        with err.status("Migrating the embedded database ..."):
            migrate.upgrade(url)
        return
    current, head = migrate.current_revision(url), migrate.head_revision()
    if current != head:
        err.print(f"[red]error:[/red] the database is at revision {current or '<empty>'}, the code needs {head}: run `rac db upgrade`")
        raise typer.Exit(1)


def open_database(settings: Settings | None = None):  # type: ignore[no-untyped-def]
    """The database of the settings (default: the environment's), migrated first if it is the embedded one."""
    from storage.db import Database

    settings = settings or load_settings()
    prepare_database(settings)
    return Database(settings.resolved_database_url)


def recover_crashed_episodes(settings: Settings) -> None:
    """Episodes left ``recording`` by a crash become ``incomplete`` (embedded database only).

    On a shared PostgreSQL database another machine's station may be recording right now
    on its own frame store, so recovery there is left to ``rac db recover``.
    """
    from storage.db import Database, is_sqlite
    from storage.framestore import FrameStore
    from storage.compaction import recover_compactions
    from storage.recovery import recover

    if not is_sqlite(settings.resolved_database_url):
        return
    db = Database(settings.resolved_database_url)
    store = FrameStore(settings.frames_dir)
    try:
        recovered = [r for r in recover(db, store) if r.marked_incomplete]
    finally:
        db.dispose()
    for r in recovered:
        err.print(f"recovered episode {r.episode_id}: incomplete, {r.committed_frames} committed frames kept")
    for leftover in recover_compactions(store):
        if leftover.form == "jpeg":
            err.print(f"episode {leftover.episode_id}: removed a half-written video; it is compacted again")
