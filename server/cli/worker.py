"""``rac worker``: the background training worker."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.console import Console


def register(app: typer.Typer) -> None:
    """Add ``rac worker`` to the top-level app."""

    @app.command("worker")
    def worker(
        once: Annotated[bool, typer.Option("--once", help="Run at most one job, then exit.")] = False,
        max_jobs: Annotated[int | None, typer.Option("--max-jobs", min=1, help="Exit after this many jobs.")] = None,
        poll: Annotated[float, typer.Option("--poll", min=0.1, help="Seconds between polls of an empty queue.")] = 2.0,
        stale_after: Annotated[float, typer.Option("--stale-after", min=1.0, help="Re-queue running jobs whose heartbeat is older (s).")] = 120.0,
        heartbeat: Annotated[float, typer.Option("--heartbeat", min=0.1, help="Heartbeat interval while training (s).")] = 5.0,
        device: Annotated[str, typer.Option("--device", help="Torch device: auto, cpu, cuda, cuda:N.")] = "auto",
        worker_id: Annotated[str | None, typer.Option("--id", help="Worker name in job rows (default host:pid).")] = None,
    ) -> None:
        """Claim queued training jobs, train on each round's snapshot, register checkpoints."""
        from server.settings import get_settings
        from server.worker import TrainingWorker, WorkerConfig
        from storage.db import Database
        from storage.framestore import FrameStore

        console = Console(highlight=False)
        settings = get_settings()
        db = Database(settings.resolved_database_url)
        cfg = WorkerConfig(poll_s=poll, stale_after_s=stale_after, heartbeat_s=heartbeat, device=device,
                           **({"worker_id": worker_id} if worker_id else {}))
        w = TrainingWorker(db, FrameStore(settings.frames_dir, chunk_size=settings.frame_chunk_size),
                           settings.artifacts_dir, cfg)
        console.print(f"worker {cfg.worker_id} polling {settings.resolved_database_url.split('@')[-1]}")
        try:
            outcomes = w.run_forever(max_jobs=1 if once else max_jobs) if not once else [o for o in [w.run_once()] if o]
        except KeyboardInterrupt:
            outcomes = []
        finally:
            db.dispose()
        for o in outcomes:
            console.print(f"job {o.job_id}: {o.status}, {o.steps} steps, loss {o.loss}, checkpoint {o.checkpoint_id}"
                          + (f", error: {o.error}" if o.error else "") + f" ({o.wall_s:.1f} s)")
        if any(o.status == "failed" for o in outcomes):
            raise typer.Exit(1)
