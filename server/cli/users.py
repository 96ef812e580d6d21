"""``rac user`` and ``rac token`` commands: create users and their API tokens from the shell."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.console import Console

from rac_core.errors import RacError
from rac_core.vocabulary import Role
from server.cli.serve import open_database

user_app = typer.Typer(no_args_is_help=True)
token_app = typer.Typer(no_args_is_help=True)

err = Console(stderr=True, highlight=False, soft_wrap=True)


@user_app.command("create")
def create_user(
    name: Annotated[str, typer.Argument(help="Unique user name.")],
    role: Annotated[Role, typer.Option("--role", "-r", help="operator, supervisor or admin.")] = Role.OPERATOR,
) -> None:
    """Create a user with a role; then give them a token with `rac token create NAME`."""
    from storage.repositories import users

    db = open_database()
    try:
        with db.session() as session:
            user = users.create_user(session, name=name.strip(), role=role)
            err.print(f"created user {user.name!r} (id {user.id}, role {user.role.value})")
    except RacError as exc:
        err.print(f"[red]error:[/red] {exc.message}")
        raise typer.Exit(1) from None
    finally:
        db.dispose()


@token_app.command("create")
def create_token(
    user: Annotated[str, typer.Argument(help="User name (or numeric id).")],
    name: Annotated[str, typer.Option("--name", "-n", help="What the token is for, e.g. 'laptop'.")] = "",
) -> None:
    """Create an API token for USER and print it once on stdout (only its hash is stored)."""
    from server.auth import hash_token, new_token
    from storage.repositories import users

    db = open_database()
    token = new_token()
    try:
        with db.session() as session:
            try:
                row = users.get_user_by_name(session, user)
            except RacError:
                if not user.isdigit():
                    raise
                row = users.get_user(session, int(user))
            users.create_token(session, row.id, token_hash=hash_token(token), name=name)
            who = f"{row.name!r} ({row.role.value})"
    except RacError as exc:
        err.print(f"[red]error:[/red] {exc.message}")
        raise typer.Exit(1) from None
    finally:
        db.dispose()
    err.print(f"token for {who}; it is shown only now, store it:")
    typer.echo(token)
