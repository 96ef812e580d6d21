"""README is the manual: it opens with the two commands and lists every command and setting."""

from __future__ import annotations

from pathlib import Path

import typer.main

from rac_app.cli import app
from server.settings import Settings

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def _command_paths(command, prefix=()):
    subcommands = getattr(command, "commands", None)
    if subcommands:
        for name, sub in subcommands.items():
            yield from _command_paths(sub, (*prefix, name))
    else:
        yield " ".join(prefix)


def test_readme_opens_with_make_run_and_make_test():
    head = README[:400]
    assert "make run" in head and "make test" in head


def test_readme_lists_every_cli_command():
    paths = list(_command_paths(typer.main.get_command(app)))
    assert len(paths) >= 14
    missing = [p for p in paths if f"`rac {p}" not in README]
    assert not missing, f"README does not document: {missing}"


def test_readme_lists_every_setting():
    missing = [name for name in Settings.model_fields if f"RAC_{name.upper()}" not in README]
    assert not missing, f"README does not document: {missing}"
