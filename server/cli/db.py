"""``rac db``: schema migrations (upgrade, current, check) and crash recovery of episodes and evaluations."""

from __future__ import annotations

import contextlib
import datetime as dt
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from server.cli.tables import cli_table, print_table
from server.settings import get_settings

app = typer.Typer(no_args_is_help=True)

MAX_DIFF_CHARS = 200  # a listed schema difference is cut to this many characters

DatabaseUrl = Annotated[
    str | None,
    typer.Option(
        "--database-url",
        help="SQLAlchemy URL to use instead of RAC_DATABASE_URL (default: the SQLite file in RAC_DATA_DIR).",
        show_default=False,
    ),
]


def _console() -> Console:
    return Console(highlight=False, soft_wrap=True)


def _url(override: str | None) -> str:
    return override or get_settings().resolved_database_url


def _shown(url: str) -> str:
    """The URL with any password masked, for printing."""
    return re.sub(r"(://[^:/@]+:)[^@]*@", r"\1***@", url)


@contextlib.contextmanager
def _reaching(url: str) -> Iterator[None]:
    """Turn a database that cannot be reached or read into a one-line error and exit code 2."""
    try:
        yield
    except (typer.Exit, KeyboardInterrupt):
        raise
    except Exception as exc:  # noqa: BLE001 - the CLI's edge: say what failed, no traceback
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        _console().print(f"[red]cannot use database {_shown(url)}[/red]: {type(exc).__name__}: {first}")
        raise typer.Exit(2) from None


@app.command("upgrade")
def upgrade(
    revision: Annotated[str, typer.Argument(help="Target revision.")] = "head",
    database_url: DatabaseUrl = None,
) -> None:
    """Upgrade the database schema to REVISION (default: the newest migration)."""
    from storage import migrate

    url = _url(database_url)
    console = _console()
    with _reaching(url):
        before = migrate.current_revision(url)
        with console.status(f"Upgrading {_shown(url)} ..."):
            migrate.upgrade(url, revision)
        after = migrate.current_revision(url)
    console.print(f"database {_shown(url)}: {before or '<empty>'} -> {after}")


@app.command("current")
def current(database_url: DatabaseUrl = None) -> None:
    """Print the database's schema revision and the newest migration."""
    from storage import migrate

    url = _url(database_url)
    with _reaching(url):
        revision = migrate.current_revision(url)
    head = migrate.head_revision()
    state = "up to date" if revision == head else "behind: run `rac db upgrade`"
    _console().print(f"database {_shown(url)}\ncurrent: {revision or '<empty>'}\nhead:    {head}\n{state}")


@app.command("check")
def check(database_url: DatabaseUrl = None) -> None:
    """Compare the database (at the migrations' head) with the ORM models; exit 1 listing any difference."""
    from storage import migrate

    url = _url(database_url)
    console = _console()
    with _reaching(url):
        try:
            migrate.check(url)
        except migrate.SchemaMismatch as exc:
            console.print(f"[red]models and migrations disagree[/red] on {_shown(url)}:")
            for line in _differences(str(exc)):
                console.print(f"  - {line}", markup=False)
            raise typer.Exit(1) from None
    console.print(f"no difference: {_shown(url)} at {migrate.head_revision()} matches the models")


def _differences(message: str) -> list[str]:
    """Alembic reports differences as one Python list of operations on one line; one line per operation."""
    head, sep, rest = message.partition(": [")
    if not sep:
        return [message.strip()]
    items: list[str] = []
    depth, start, quote = 0, 0, ""
    body = rest.rstrip().removesuffix("]")
    for pos, char in enumerate(body):
        if quote:
            quote = "" if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char in "([{":
            depth += 1
        elif char in ")]}":
            depth -= 1
        elif char == "," and depth == 0:
            items.append(body[start:pos])
            start = pos + 1
    items.append(body[start:])
    return [f"{item.strip()[:MAX_DIFF_CHARS]}" for item in items if item.strip()] or [head]


@app.command("recover")
def recover(
    database_url: DatabaseUrl = None,
    frames_dir: Annotated[
        Path | None,
        typer.Option(help="Frame-store folder to use instead of RAC_DATA_DIR/frames.", show_default=False),
    ] = None,
    evaluations_older_than: Annotated[
        float | None,
        typer.Option(
            "--evaluations-older-than",
            min=0.0,
            help="Only fail running evaluations started more than this many seconds ago, sparing a `rac eval` "
            "that is running now (default: every running evaluation).",
            show_default=False,
        ),
    ] = None,
) -> None:
    """Mark episodes left `recording` by a crash as `incomplete` (keeping every committed frame) and
    evaluations left `running` as `failed`."""
    from storage.db import Database
    from storage.framestore import FrameStore
    from storage.compaction import recover_compactions
    from storage.recovery import recover as run_recovery
    from storage.repositories import evaluations

    settings = get_settings()
    url = _url(database_url)
    store = FrameStore(frames_dir or settings.frames_dir, chunk_size=settings.frame_chunk_size)
    console = _console()
    db = Database(url)
    older_than = None if evaluations_older_than is None else dt.timedelta(seconds=evaluations_older_than)
    try:
        with _reaching(url), Progress(
            TextColumn("recovering episodes"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=console,
            transient=True,
        ) as progress:
            task = progress.add_task("recover", total=None)
            results = run_recovery(
                db, store, on_progress=lambda done, total: progress.update(task, completed=done, total=total)
            )
        with _reaching(url), db.session() as session:
            failed_evaluations = evaluations.fail_running(session, older_than=older_than)
        leftovers = recover_compactions(store)
    finally:
        db.dispose()
    if not results:
        console.print("nothing to recover: no episode is left recording")
    else:
        table = cli_table("Recovered episodes", "episode", "status", "committed frames", "dropped files",
                          right=("episode", "committed frames", "dropped files"))
        for r in results:
            status = "incomplete" if r.marked_incomplete else "[yellow]writer alive, left recording[/yellow]"
            table.add_row(str(r.episode_id), status, str(r.committed_frames), str(len(r.dropped_files)))
        print_table(console, table)
    for leftover in leftovers:
        what = ("a half-written video, compacted again later" if leftover.form == "jpeg"
                else "JPEG chunks of a finished compaction")
        console.print(f"episode {leftover.episode_id}: removed {what} ({', '.join(leftover.dropped_files)})")
    if failed_evaluations:
        n = len(failed_evaluations)
        console.print(f"marked {n} interrupted evaluation{'s' if n != 1 else ''} failed: "
                      f"{', '.join(map(str, failed_evaluations))}")
    else:
        console.print("no evaluation is left running" + ("" if older_than is None else
                                                        f" for more than {evaluations_older_than:g} s"))
