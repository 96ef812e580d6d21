"""Progress bars of the long commands (``rac collect``, ``rac worker``, ``rac heatmap build``).

One layout for all: what is counted, a bar, done/total, the rate, any extra columns (the
worker's loss), the time left. The bar is drawn on the console it is given: a command with
``--json`` passes a stderr console so stdout stays one clean JSON document. It is off when
that console is not a terminal (a log file or a pipe gets no redraws) and gone when it ends.
"""

from __future__ import annotations

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TextColumn,
    TimeRemainingColumn,
)
from rich.text import Text


def format_rate(per_s: float | None, unit: str) -> str:
    """``per_s`` units a second as "12.3 steps/s", or as "4.2 s/step" when slower than one a second.

    ``unit`` is singular ("step", "episode"); "?" when there is no estimate yet.
    """
    if per_s is None or per_s <= 0:
        return f"? {unit}s/s"
    if per_s >= 1:
        return f"{per_s:,.1f} {unit}s/s"
    return f"{1 / per_s:,.1f} s/{unit}"


class RateColumn(ProgressColumn):
    """The task's rate (see ``format_rate``).

    A task's ``unit`` field overrides the column's unit, and its ``per_s`` field rich's estimate
    (for a count that the command measures itself, e.g. over more than one task's range).
    """

    def __init__(self, unit: str) -> None:
        super().__init__()
        self.unit = unit

    def render(self, task: Task) -> Text:
        speed = task.fields.get("per_s")
        if speed is None:
            speed = task.finished_speed or task.speed
        return Text(format_rate(speed, str(task.fields.get("unit", self.unit))), style="progress.data.speed")


def progress_bar(
    console: Console,
    *extra: ProgressColumn,
    unit: str | None,
    speed_estimate_period: float = 60.0,
) -> Progress:
    """A transient progress display on ``console``: description, bar, done/total, rate, ``extra``, time left.

    ``unit``: what the rate counts (singular); None leaves the rate out, for an ``extra`` column
    that shows its own. ``speed_estimate_period``: seconds of updates the rate and the time left
    are estimated from (make it span a few updates: a collection episode takes up to a minute).
    A line stays within 80 columns for descriptions up to about 20 characters.
    """
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(bar_width=24),
        MofNCompleteColumn(),
        *(() if unit is None else (RateColumn(unit),)),
        *extra,
        TimeRemainingColumn(),
        console=console,
        transient=True,
        disable=not console.is_terminal,
        speed_estimate_period=speed_estimate_period,
    )
