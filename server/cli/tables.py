"""Tables of the ``rac`` commands: nothing in a cell is ever cut off.

On a terminal narrower than a table its columns fold (a long value goes on over the next line);
anywhere else (a pipe, a log file, a test) the table is printed at its full width.
"""

from __future__ import annotations

from collections.abc import Iterable

from rich.console import Console
from rich.measure import Measurement
from rich.table import Table

UNLIMITED = 100_000  # characters: the width a table is measured at when nothing bounds it


def cli_table(title: str, *columns: str, right: Iterable[str] = ()) -> Table:
    """A table whose columns fold instead of ending in an ellipsis; ``right`` ones are right-aligned."""
    right = set(right)
    table = Table(title=title)
    for name in columns:
        table.add_column(name, overflow="fold", justify="right" if name in right else "left")
    return table


def print_table(console: Console, table: Table) -> None:
    """Print ``table`` folded to the terminal's width, or whole where there is no terminal."""
    if console.is_terminal:
        console.print(table)
        return
    widest = Measurement.get(console, console.options.update_width(UNLIMITED), table).maximum
    Console(file=console.file, width=max(console.width, widest), highlight=False).print(table)
