"""``rac study run``: a simulation study, protocols side by side at equal human frames (``server.study``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import Progress, TextColumn

from rac_core.errors import RacError

app = typer.Typer(no_args_is_help=True)


class ArmBars:
    """One progress bar per arm, fed by the study's events (``server.study.Study``)."""

    def __init__(self, bar: Progress) -> None:
        self.bar = bar
        self.tasks: dict[str, int] = {}

    def __call__(self, event: dict) -> None:
        arm, kind = event["arm"], event["kind"]
        if kind == "stage":
            if arm in self.tasks:
                self.bar.remove_task(self.tasks[arm])
            self.tasks[arm] = self.bar.add_task(f"{arm}: {event['name']}", total=max(1, event["total"]), note="")
        elif kind == "advance" and arm in self.tasks:
            self.bar.advance(self.tasks[arm])
        elif kind == "train" and arm in self.tasks:
            self.bar.update(self.tasks[arm], completed=event["step"], note=f"loss {event['loss']:.4f}")
        elif kind == "say":
            self.bar.console.print(f"[dim]{arm}[/dim] {event['message']}")
        elif kind == "step":
            self.bar.console.print(f"[green]step done[/green]: {arm} round {event['round']}")


def _config(config: Path | None, profile: str | None):
    from server.study import StudyConfig

    if (config is None) == (profile is None):
        raise typer.BadParameter("give exactly one of --config FILE and --profile NAME")
    return StudyConfig.load(config) if config is not None else StudyConfig.profile(profile)


@app.command("run")
def run(
    config: Annotated[Path | None, typer.Option(
        "--config", help="Study config (TOML or JSON): name, arms, sizes, training.")] = None,
    profile: Annotated[str | None, typer.Option(
        "--profile", help="A built-in config instead: quick (a smoke test) or paper (sized for power).")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Folder for the report, figures and state (default: <data dir>/studies/<name>).")] = None,
    resume: Annotated[bool, typer.Option(
        "--resume", help="Continue the study in --out from its last committed step.")] = False,
    jobs: Annotated[int | None, typer.Option(
        "--jobs", min=1, help="Arms run at once, each in its own process (default: the cores available).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print report.json as one JSON object, last line.")] = False,
) -> None:
    """Run a study: one round 0 and pi_0 shared by every arm, then K rounds per arm, every checkpoint evaluated."""
    from server.cli.progress import progress_bar
    from server.cli.serve import load_settings, prepare_database
    from server.study import REPORT_MD, StudyPaths, run_study

    err = Console(highlight=False, stderr=True)
    try:
        cfg = _config(config, profile)
    except RacError as exc:
        err.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from None
    settings = load_settings()
    prepare_database(settings)  # a study on a fresh data dir needs no `rac serve` or `rac db upgrade` first
    folder = out or settings.data_dir / "studies" / cfg.name
    paths = StudyPaths(settings.resolved_database_url, settings.frames_dir, settings.artifacts_dir,
                       settings.frame_chunk_size)
    try:
        # progress and stage lines go to stderr: stdout holds the table or the JSON alone
        with progress_bar(err, TextColumn("{task.fields[note]}"), unit="unit", speed_estimate_period=600.0) as bar:
            report = run_study(paths, cfg, folder, resume=resume, jobs=jobs, progress=ArmBars(bar))
    except RacError as exc:
        err.print(f"[red]{exc}[/red]")
        raise typer.Exit(1) from None
    if as_json:
        typer.echo(json.dumps(report))
    else:
        typer.echo((folder / REPORT_MD).read_text())
