"""The progress bars' rate column: units a second, or seconds a unit when slow."""

from __future__ import annotations

import io

from rich.console import Console

from server.cli.progress import format_rate, progress_bar


def test_rates_read_as_units_a_second_or_seconds_a_unit():
    assert format_rate(1234.5, "frame") == "1,234.5 frames/s"
    assert format_rate(1.0, "step") == "1.0 steps/s"
    assert format_rate(0.04, "episode") == "25.0 s/episode"
    assert format_rate(None, "episode") == "? episodes/s" == format_rate(0.0, "episode")


def test_the_bar_is_off_on_a_console_that_is_not_a_terminal():
    out = io.StringIO()
    with progress_bar(Console(file=out, force_terminal=False), unit="step") as bar:
        bar.add_task("job 1", total=3, completed=3)
    assert out.getvalue() == ""
    drawn = io.StringIO()
    with progress_bar(Console(file=drawn, force_terminal=True, width=100), unit="step") as bar:
        task = bar.add_task("job 1", total=3)
        bar.update(task, completed=1)
        bar.update(task, completed=3)
    assert "job 1" in drawn.getvalue() and "3/3" in drawn.getvalue()


def test_a_task_can_carry_its_own_unit_and_measured_rate():
    drawn = io.StringIO()
    with progress_bar(Console(file=drawn, force_terminal=True, width=100), unit="frame") as bar:
        bar.add_task("episodes", total=2, completed=1, unit="episode", per_s=0.5)
        bar.add_task("episode 7", total=10, completed=10, per_s=250.0)
    assert "2.0 s/episode" in drawn.getvalue() and "250.0 frames/s" in drawn.getvalue()
