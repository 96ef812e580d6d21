"""``rac study run``: a simulation study, protocols side by side at equal human frames (``server.study``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import TextColumn

from rac_core.errors import RacError

app = typer.Typer(no_args_is_help=True)


@app.command("run")
def run(
    config: Annotated[Path, typer.Option("--config", help="Study config (TOML or JSON): name, arms, sizes, training.")],
    out: Annotated[Path | None, typer.Option(
        "--out", help="Folder for report.md and the study's state (default: <data dir>/studies/<name>).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the study in --out from its last committed step.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as one JSON object, last line.")] = False,
) -> None:
    """Run a study: one round 0 and pi_0 shared by every arm, then K rounds per arm, every checkpoint evaluated."""
    from server.cli.progress import progress_bar
    from server.settings import get_settings
    from server.study import Study, StudyConfig
    from storage.db import Database
    from storage.framestore import FrameStore

    err = Console(highlight=False, stderr=True)
    try:
        cfg = StudyConfig.load(config)
    except RacError as exc:
        err.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from None
    settings = get_settings()
    folder = out or settings.data_dir / "studies" / cfg.name
    db = Database(settings.resolved_database_url)
    store = FrameStore(settings.frames_dir, chunk_size=settings.frame_chunk_size)
    try:
        # progress and stage lines go to stderr: stdout holds the table's path or the JSON alone
        with progress_bar(err, TextColumn("{task.fields[note]}"), unit="unit", speed_estimate_period=600.0) as bar:
            current: list = [None]

            def stage(name: str, total: int) -> None:
                if current[0] is not None:
                    bar.remove_task(current[0])
                current[0] = bar.add_task(name, total=total, note="")

            def trained(p) -> None:
                bar.update(current[0], completed=p.step, note=f"loss {p.loss:.4f}")

            study = Study(db, store, settings.artifacts_dir, cfg, folder, resume=resume, say=bar.console.print,
                          on_step=lambda arm, k: bar.console.print(f"[green]step done[/green]: {arm} round {k}"),
                          on_stage=stage, on_episode=lambda _e: bar.advance(current[0]), on_train=trained,
                          on_trial=lambda _t: bar.advance(current[0]))
            report = study.run()
    except RacError as exc:
        err.print(f"[red]{exc}[/red]")
        raise typer.Exit(1) from None
    finally:
        db.dispose()
    if as_json:
        typer.echo(json.dumps(report))
    else:
        typer.echo((folder / "report.md").read_text())
