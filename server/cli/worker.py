"""``rac worker``: the background training worker."""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console

if TYPE_CHECKING:
    from rich.progress import TaskID

    from rac_core.policy.trainer import TrainProgress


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
        from rich.progress import TextColumn

        from server.cli.progress import progress_bar
        from server.settings import get_settings
        from server.training.worker import TrainingWorker, WorkerConfig
        from storage.db import Database
        from storage.framestore import FrameStore

        console = Console(highlight=False)
        settings = get_settings()
        db = Database(settings.resolved_database_url)
        cfg = WorkerConfig(poll_s=poll, stale_after_s=stale_after, heartbeat_s=heartbeat, device=device,
                           **({"worker_id": worker_id} if worker_id else {}))
        # the trainer's own rate (samples/s) stands for the rate; the time left comes from the steps
        bar = progress_bar(console, TextColumn("loss {task.fields[loss]:.4f}  {task.fields[samples_per_s]:,.0f} samples/s"),
                           unit=None)
        tasks: dict[int, TaskID] = {}

        def show(job_id: int, p: TrainProgress) -> None:
            if job_id not in tasks:  # a new job: its bar replaces the previous job's
                for old in tasks.values():
                    bar.remove_task(old)
                tasks.clear()
                # starts at the first report's step: a resumed job's earlier steps do not count as speed
                tasks[job_id] = bar.add_task(f"job {job_id}", total=p.steps, completed=p.step,
                                             loss=p.loss, samples_per_s=p.samples_per_s)
            bar.update(tasks[job_id], total=p.steps, completed=p.step, loss=p.loss, samples_per_s=p.samples_per_s)

        w = TrainingWorker(db, FrameStore(settings.frames_dir, chunk_size=settings.frame_chunk_size),
                           settings.artifacts_dir, cfg, on_progress=show)
        console.print(f"worker {cfg.worker_id} polling {settings.resolved_database_url.split('@')[-1]}")
        background = contextlib.nullcontext()
        if settings.compact_frames and not once:  # camera JPEGs into video, at nice 19 beside the training
            from storage.compaction import TranscoderProcess

            background = TranscoderProcess(settings.frames_dir, settings.resolved_database_url)
        try:
            with background, bar:
                outcomes = (w.run_forever(max_jobs=1 if once else max_jobs) if not once
                            else [o for o in [w.run_once()] if o])
        except KeyboardInterrupt:
            outcomes = []
        finally:
            db.dispose()
        for o in outcomes:
            console.print(f"job {o.job_id}: {o.status}, {o.steps} steps, loss {o.loss}, checkpoint {o.checkpoint_id}"
                          + (f", error: {o.error}" if o.error else "") + f" ({o.wall_s:.1f} s)")
        if any(o.status == "failed" for o in outcomes):
            raise typer.Exit(1)
