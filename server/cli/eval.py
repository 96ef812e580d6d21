"""``rac eval``: seeded evaluation of a checkpoint in the simulator."""

from __future__ import annotations

import json
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from rac_core.errors import RacError


def register(app: typer.Typer) -> None:
    """Add ``rac eval`` to the top-level app."""

    @app.command("eval")
    def evaluate(
        checkpoint: Annotated[int, typer.Option("--checkpoint", help="Checkpoint id.")],
        trials: Annotated[int, typer.Option("--trials", min=1, help="Seeded rollouts.")] = 50,
        seed: Annotated[int, typer.Option("--seed", help="Trial i uses seed + i.")] = 0,
        max_seconds: Annotated[float, typer.Option("--max-seconds", min=1.0, help="Rollout time limit (s).")] = 60.0,
        device: Annotated[str, typer.Option("--device", help="Torch device for inference.")] = "cpu",
        request_at: Annotated[int | None, typer.Option(
            "--request-at", min=1, help="Actions run from each chunk before the next is inferred (default H/2).")] = None,
        noise_scale: Annotated[float, typer.Option(
            "--noise-scale", min=0.0, help="Scale of the sampler's initial noise (1: as trained).")] = 1.0,
        as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    ) -> None:
        """Evaluate a checkpoint (no human): success rate (95% Wilson), mean progress (95% CI), recoveries, length."""
        from server.evaluate import evaluate_checkpoint
        from server.settings import get_settings
        from storage.db import Database

        console = Console(highlight=False, stderr=as_json)
        settings = get_settings()
        db = Database(settings.resolved_database_url)
        try:
            with Progress(TextColumn("evaluating"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                          console=console, transient=True, disable=as_json) as bar:
                task = bar.add_task("trials", total=trials)
                evaluation_id, summary = evaluate_checkpoint(
                    db, settings.artifacts_dir, checkpoint, trials=trials, seed=seed, max_episode_s=max_seconds,
                    device=device, on_trial=lambda _r: bar.advance(task), request_at=request_at, noise_scale=noise_scale)
        except RacError as exc:
            console.print(f"[red]{exc}[/red]")
            raise typer.Exit(1) from None
        finally:
            db.dispose()
        d = summary.as_dict()
        if as_json:
            typer.echo(json.dumps({"evaluation_id": evaluation_id, **d}, indent=2))
            return
        console.print(
            f"evaluation {evaluation_id} of checkpoint {checkpoint}: {trials} trials\n"
            f"  success rate   {d['success_rate']:.3f}  (95% Wilson {d['success_low']:.3f} .. {d['success_high']:.3f})\n"
            f"  mean progress  {d['progress_mean']:.2f}  (95% CI {d['progress_low']:.2f} .. {d['progress_high']:.2f})\n"
            f"  recoveries     {d['recoveries_mean']:.2f} per trial\n"
            f"  rollout length {d['length_mean']:.0f} frames"
        )
