"""CLI tables never cut a value off: folded on a narrow terminal, whole in a pipe."""

from __future__ import annotations

import io
import re

from rich.console import Console

from server.cli.collect import episode_table
from server.cli.tables import print_table

ROWS = [
    {"episode_id": 1234, "outcome": "success", "progress": 3, "length": 1534, "human_frames": 1534,
     "charged": 1534, "segments": [["demo", 0, 1533]], "end": "task_success"},
    {"episode_id": 1235, "outcome": "failure", "progress": 1, "length": 2201, "human_frames": 640,
     "charged": 2201, "segments": [["policy", 0, 1560], ["recovery", 1561, 1800], ["correction", 1801, 2200]],
     "end": "end_intervention"},
]
VALUES = ["1234", "1235", "demo[0-1533]", "policy[0-1560]", "recovery[1561-1800]", "correction[1801-2200]",
          "task_success", "end_intervention"]


def _render(width: int, *, terminal: bool) -> str:
    buf = io.StringIO()
    console = Console(file=buf, width=width, force_terminal=terminal, color_system=None)
    print_table(console, episode_table("experiment 1, round 1", ROWS))
    return buf.getvalue()


def _columns(text: str) -> list[str]:
    """Each body column's text read top to bottom, its folded pieces joined (cells split on the box lines)."""
    body = [line for line in text.splitlines() if line.startswith("│")]
    cells = [[c.strip() for c in re.split("│", line)[1:-1]] for line in body]
    return ["".join(row[i] for row in cells) for i in range(len(cells[0]))]


def test_a_pipe_gets_every_value_whole():
    text = _render(60, terminal=False)
    assert "…" not in text
    for value in VALUES:
        assert value in text


def test_a_narrow_terminal_folds_values_instead_of_cutting_them():
    text = _render(60, terminal=True)
    assert "…" not in text
    assert max(len(line) for line in text.splitlines()) <= 60
    joined = "".join(_columns(text))
    for value in VALUES:
        assert value in joined, f"{value} is cut off:\n{text}"
