"""``rac eval``: seeded evaluation of a checkpoint in the simulator."""

from __future__ import annotations

import json
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import TextColumn

from rac_core.errors import RacError
from rac_core.station import EPISODE_LIMIT_S


def register(app: typer.Typer) -> None:
    """Add ``rac eval`` to the top-level app."""

    @app.command("eval")
    def evaluate(
        checkpoint: Annotated[int, typer.Option("--checkpoint", help="Checkpoint id.")],
        trials: Annotated[int, typer.Option("--trials", min=1, help="Seeded rollouts.")] = 50,
        seed: Annotated[int, typer.Option("--seed", help="Trial i uses seed + i.")] = 0,
        max_seconds: Annotated[float, typer.Option("--max-seconds", min=1.0, help="Rollout time limit (s).")] = EPISODE_LIMIT_S,
        device: Annotated[str, typer.Option("--device", help="Torch device for inference.")] = "cpu",
        request_at: Annotated[int | None, typer.Option(
            "--request-at", min=1, help="Actions run from each chunk before the next is inferred (default: the policy's own; sim-cpu runs the whole chunk).")] = None,
        noise_scale: Annotated[float, typer.Option(
            "--noise-scale", min=0.0, help="Scale of the sampler's initial noise (1: as trained).")] = 1.0,
        workers: Annotated[int | None, typer.Option(
            "--workers", min=1, help="Processes stepping trials in lock-step batches (default: one per core).")] = None,
        as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    ) -> None:
        """Evaluate a checkpoint (no human): success rate (95% Wilson), mean progress (95% CI), recoveries, length."""
        from server.cli.progress import progress_bar
        from server.training.evaluate import evaluate_checkpoint
        from server.settings import get_settings
        from storage.db import Database

        console = Console(highlight=False, stderr=as_json)
        settings = get_settings()
        db = Database(settings.resolved_database_url)
        try:
            # the bar is drawn on stderr: with --json, stdout holds the JSON alone
            with progress_bar(Console(stderr=True), TextColumn("{task.fields[done]}"), unit="trial",
                              speed_estimate_period=600.0) as bar:
                task = bar.add_task("evaluating", total=trials, done="")
                wins = [0]

                def advance(result) -> None:
                    wins[0] += result.success
                    bar.update(task, advance=1, done=f"{wins[0]} succeeded")

                evaluation_id, summary, flat = evaluate_checkpoint(
                    db, settings.artifacts_dir, checkpoint, trials=trials, seed=seed, max_episode_s=max_seconds,
                    device=device, on_trial=advance, request_at=request_at, noise_scale=noise_scale,
                    workers=workers)
        except RacError as exc:
            console.print(f"[red]{exc}[/red]")
            raise typer.Exit(1) from None
        finally:
            db.dispose()
        d = flat
        if as_json:
            typer.echo(json.dumps({"evaluation_id": evaluation_id, **d}, indent=2))
            return
        console.print(
            f"evaluation {evaluation_id} of checkpoint {checkpoint}: {trials} trials\n"
            f"  success rate   {d['success_rate']:.3f}  (95% Wilson {d['success_low']:.3f} .. {d['success_high']:.3f})\n"
            f"  mean progress  {d['progress_mean']:.2f}  (95% CI {d['progress_low']:.2f} .. {d['progress_high']:.2f})\n"
            f"  recoveries     {d['recoveries_mean']:.2f} per trial\n"
            f"  rollout length {d['length_mean']:.0f} frames\n"
            f"  milestones     (share of trials reaching each, 95% Wilson)"
        )
        width = max(len(name) for name in d["milestones"])
        for name, m in d["milestones"].items():
            console.print(f"    {name:<{width}}  {m['rate']:.2f}  ({m['low']:.2f} .. {m['high']:.2f})")
