"""``rac collect``: headless scripted collection on the simulator into the DB and frame store."""

from __future__ import annotations

import json
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from rac_core.errors import Conflict, RacError
from rac_core.station import EPISODE_LIMIT_S
from rac_core.vocabulary import EpisodeMode, Protocol
from server.cli.tables import cli_table, print_table


def episode_table(title: str, rows: list[dict]) -> Table:
    """One line per episode; its segments one per line (``kind[first-last]``), nothing cut off."""
    table = cli_table(title, "episode", "outcome", "progress", "frames", "human", "charged", "segments", "ended by",
                      right=("episode", "progress", "frames", "human", "charged"))
    for row in rows:
        segs = "\n".join(f"{k}[{a}-{b}]" for k, a, b in row["segments"])
        table.add_row(str(row["episode_id"]), row["outcome"], str(row["progress"]), str(row["length"]),
                      str(row["human_frames"]), str(row["charged"]), segs, str(row["end"]))
    return table


def camera_choice(text: str, console: Console) -> tuple[str, ...]:
    """``--cameras``: ``all`` (the default), ``none``, or comma-separated names; exit 2 naming a bad one."""
    from rac_core.sim.scene import CAMERAS

    choice = text.strip().lower()
    if choice == "all":
        return CAMERAS
    if choice == "none":
        return ()
    names = tuple(n.strip() for n in choice.split(",") if n.strip())
    unknown = [n for n in names if n not in CAMERAS]
    if unknown or not names:
        console.print(f"[red]--cameras: unknown camera {', '.join(unknown) if unknown else repr(text)}; "
                      f"use all, none or some of {', '.join(CAMERAS)}[/red]")
        raise typer.Exit(2)
    return names


def camera_frames(store, episode_id: int, cameras: tuple[str, ...]) -> dict[str, int]:
    """Frames of the episode that carry an image, per recorded camera."""
    import numpy as np

    if not cameras or store.committed_frames(episode_id) == 0:
        return {name: 0 for name in cameras}
    reader = store.reader(episode_id)
    return {name: int(np.isfinite(reader.camera_times(name)).sum()) for name in cameras}


def camera_summary(cameras: tuple[str, ...], rows: list[dict], image_size: tuple[int, int]) -> str:
    """The summary's camera line: what was recorded, or that nothing was and why."""
    if not cameras:
        return "cameras: none recorded (--cameras none); replays show no images and vision policies cannot train"
    counts = ", ".join(f"{name} {sum(r['camera_frames'][name] for r in rows)}" for name in cameras)
    return f"cameras: recorded {counts} frames ({image_size[0]}x{image_size[1]})"


def collection_checkpoint(db, experiment_id: int, round_index: int, protocol: Protocol | None,
                          checkpoint: int | None, *, baseline: bool) -> int | None:
    """The checkpoint a collection into round ``round_index`` runs (None: no policy or the baseline).

    Conflict (the command exits 2) when the round does not collect, or when its default policy
    pi_(k-1) is not trained yet: a collection then would charge the round to another policy.
    """
    from rac_core.budget import round_label
    from rac_core.vocabulary import RoundStatus
    from server.station.collect import arbitration_for
    from storage.repositories import budget, checkpoints, experiments

    with db.session() as session:
        rnd = budget.round_by_index(session, experiment_id, round_index)
        if rnd.status != RoundStatus.COLLECTING:
            raise Conflict(f"{round_label(rnd.index, rnd.id, experiment_id)} is {rnd.status.value}: nothing "
                           f"more is collected into it (rac round open --experiment {experiment_id} opens the next)",
                           round_id=rnd.id)
        demo = arbitration_for(protocol or experiments.get_experiment(session, experiment_id).protocol,
                               round_index)[1] == EpisodeMode.DEMO
        if demo or baseline or checkpoint is not None:
            return None if demo or baseline else checkpoint
        try:
            return checkpoints.previous_round_checkpoint(session, experiment_id, round_index)
        except checkpoints.PolicyNotReady as exc:
            raise checkpoints.PolicyNotReady(f"{exc}; wait for it (rac worker), or pass --checkpoint ID or "
                                             "--baseline") from None


def register(app: typer.Typer) -> None:
    """Add ``rac collect`` to the top-level app."""

    @app.command("collect")
    def collect(
        experiment: Annotated[int, typer.Option("--experiment", help="Experiment id.")],
        round_index: Annotated[int, typer.Option("--round", help="Round index k (0 = demonstrations).")],
        episodes: Annotated[int, typer.Option("--episodes", min=1, help="Most episodes to run; stops when the round closes.")] = 10,
        operator: Annotated[str, typer.Option("--operator", help="Who intervenes: 'scripted' (the sim expert).")] = "scripted",
        protocol: Annotated[Protocol | None, typer.Option("--protocol", help="Override the experiment's protocol.")] = None,
        seed: Annotated[int, typer.Option("--seed", help="Episode i uses seed + i.")] = 0,
        failure_rate: Annotated[float, typer.Option("--failure-rate", min=0.0, max=1.0, help="Mistakes per sub-task of the weak baseline policy.")] = 0.3,
        max_seconds: Annotated[float, typer.Option("--max-seconds", min=1.0, help="Episode time limit (s).")] = EPISODE_LIMIT_S,
        checkpoint: Annotated[int | None, typer.Option(
            "--checkpoint", help="Checkpoint id of the policy the operator watches in rounds k >= 1 "
                                 "(default: pi_(k-1), the checkpoint round k-1 trained).")] = None,
        baseline: Annotated[bool, typer.Option(
            "--baseline", help="In rounds k >= 1, watch the weak scripted baseline instead of a checkpoint.")] = False,
        cameras: Annotated[str, typer.Option(
            "--cameras", help="Cameras to record: all, none, or names (overhead,left_wrist,right_wrist).")] = "all",
        as_json: Annotated[bool, typer.Option("--json", help="Print one JSON document instead of tables.")] = False,
    ) -> None:
        """Run a headless collection into round K of an experiment and print the round's ledger."""
        from server.cli.progress import progress_bar
        from server.settings import get_settings
        from server.station.collect import CollectPlan, run_collection
        from storage.db import Database
        from storage.framestore import FrameStore

        console = Console(highlight=False, stderr=as_json, soft_wrap=True)
        if operator != "scripted":
            console.print(f"[red]unknown operator {operator!r}: only 'scripted' runs headless[/red]")
            raise typer.Exit(2)
        recorded = camera_choice(cameras, console)
        if baseline and checkpoint is not None:
            console.print("[red]--baseline and --checkpoint name two policies: give one[/red]")
            raise typer.Exit(2)
        settings = get_settings()
        db = Database(settings.resolved_database_url)
        store = FrameStore(settings.frames_dir, chunk_size=settings.frame_chunk_size)
        try:
            checkpoint = collection_checkpoint(db, experiment, round_index, protocol, checkpoint, baseline=baseline)
        except RacError as exc:
            db.dispose()
            console.print(str(exc), style="red", markup=False)
            raise typer.Exit(2 if isinstance(exc, Conflict) else 1) from None
        plan = CollectPlan(experiment_id=experiment, round_index=round_index, episodes=episodes,
                           protocol=protocol, seed=seed, failure_rate=failure_rate, max_episode_s=max_seconds,
                           cameras=recorded, image_size=(settings.camera_height, settings.camera_width))
        rows = []
        try:
            policy = None
            if checkpoint is not None:
                from server.station.checkpoint_policy import CheckpointPolicy

                policy = CheckpointPolicy.load(db, settings.artifacts_dir, checkpoint)
            # with --json the console is stderr's: the bar never mixes into the JSON on stdout
            with progress_bar(console, unit="episode", speed_estimate_period=3600.0) as bar:
                task = bar.add_task("collecting episodes", total=episodes)

                def tick(result) -> None:
                    bar.advance(task)

                report = run_collection(db, store, plan, on_episode=tick, policy=policy)
        except RacError as exc:
            console.print(f"[red]{exc}[/red]")
            raise typer.Exit(1) from None
        finally:
            db.dispose()
        for r, ivs in zip(report.episodes, report.interventions, strict=False):
            s = r.summary
            rows.append({
                "episode_id": r.episode_id, "outcome": s.outcome.value, "progress": s.progress,
                "length": s.length, "human_frames": s.human_frames, "intervened": s.intervened,
                "charged": r.charged, "segments": [list(x) for x in r.segments],
                "end": s.end_event.value if s.end_event else None, "interventions": ivs,
                "error": r.error, "camera_frames": camera_frames(store, r.episode_id, recorded),
            })
        ledger = {"round_id": report.round_id, "budget": report.budget, "charged": report.charged,
                  "ledger_total": report.ledger_total, "status": report.round_status,
                  "stopped_because": report.stopped_because}
        if as_json:
            typer.echo(json.dumps({"episodes": rows, "ledger": ledger, "cameras": list(recorded),
                                   "checkpoint_id": checkpoint}, indent=2))
            return
        print_table(console, episode_table(f"experiment {experiment}, round {round_index}", rows))
        console.print(
            f"ledger: charged {ledger['charged']} / {ledger['budget']} frames (ledger total {ledger['ledger_total']}), "
            f"round {ledger['status']}; {ledger['stopped_because']}"
        )
        console.print(camera_summary(recorded, rows, plan.image_size))
        if round_index >= 1:
            watched = (policy.metadata.name if policy is not None else
                       "the weak scripted baseline (--baseline)" if baseline else "none: demonstrations")
            console.print(f"policy: {watched}", markup=False)
