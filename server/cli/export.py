"""``rac export lerobot`` and ``rac import lerobot``: datasets in the LeRobot v3.0 format."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from rac_core.errors import RacError

export_app = typer.Typer(no_args_is_help=True)
import_app = typer.Typer(no_args_is_help=True)

err = Console(stderr=True, highlight=False, soft_wrap=True)


def parse_rounds(text: str) -> tuple[int, int]:
    """``"0..2"`` -> (0, 2); ``"1"`` -> (1, 1)."""
    try:
        first, _, last = text.partition("..")
        a, b = int(first), int(last or first)
    except ValueError:
        raise typer.BadParameter(f"expected K or A..B (round indices), got {text!r}") from None
    if a < 0 or b < a:
        raise typer.BadParameter(f"expected 0 <= A <= B, got {text!r}")
    return a, b


def _settings():  # type: ignore[no-untyped-def]
    from server.cli.serve import load_settings, prepare_database

    settings = load_settings()
    prepare_database(settings)
    return settings


@export_app.command("lerobot")
def export_lerobot(
    experiment: Annotated[int, typer.Option("--experiment", min=1, help="Experiment id.")],
    out: Annotated[Path, typer.Option("--out", help="Folder to create (must not exist, or be empty).")],
    rounds: Annotated[str | None, typer.Option("--rounds", help="Rounds A..B (or K): their Algorithm 1 frames "
                                               "(default: every round).")] = None,
    snapshot: Annotated[int | None, typer.Option("--snapshot", min=1, help="Exactly the frames of this dataset "
                                                 "snapshot.")] = None,
    all_frames: Annotated[bool, typer.Option("--all-frames", help="Every committed frame of the rounds' finished "
                                             "episodes (policy frames and evaluations too).")] = False,
    video_codec: Annotated[str, typer.Option("--video-codec", help="h264 or av1.")] = "h264",
    fps: Annotated[int | None, typer.Option("--fps", min=1, help="Dataset rate; must divide the control rate "
                                            "(default: the control rate, RAC_CONTROL_HZ).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON on stdout.")] = False,
) -> None:
    """Write an experiment's frames as a LeRobot v3.0 dataset (parquet + mp4 via PyAV)."""
    from server.cli.progress import progress_bar
    from server.interop.lerobot_export import LeRobotExporter
    from storage.db import Database
    from storage.framestore import FrameStore

    settings = _settings()
    db = Database(settings.resolved_database_url)
    exporter = LeRobotExporter(db, FrameStore(settings.frames_dir), control_hz=settings.control_hz)
    try:
        with progress_bar(Console(stderr=True), unit="frame") as bar:
            task = bar.add_task("export", total=None)
            summary = exporter.export(
                experiment, out, rounds=parse_rounds(rounds) if rounds else None, snapshot_id=snapshot,
                all_frames=all_frames, fps=fps, codec=video_codec,  # type: ignore[arg-type]
                progress=lambda done, total: bar.update(task, completed=done, total=total))
    except RacError as exc:
        err.print(f"[red]error:[/red] {exc.message}")
        raise typer.Exit(1) from None
    finally:
        db.dispose()
    body = {"out": str(summary.out), "episodes": summary.episodes, "source_episodes": summary.source_episodes,
            "frames": summary.frames, "fps": summary.fps, "cameras": list(summary.cameras),
            "seconds": round(summary.seconds, 3), "frames_per_s": round(summary.frames_per_s, 1),
            "grid_timestamp_episodes": summary.grid_timestamp_episodes, "bytes": summary.bytes}
    if as_json:
        typer.echo(json.dumps(body))
    else:
        typer.echo(f"{summary.out}: {summary.episodes} episodes ({summary.source_episodes} recorded), "
                   f"{summary.frames} frames at {summary.fps} fps, cameras {', '.join(summary.cameras) or 'none'}; "
                   f"{summary.frames_per_s:.0f} frames/s, {summary.bytes / 1e6:.1f} MB")


@import_app.command("lerobot")
def import_lerobot(
    directory: Annotated[Path, typer.Option("--dir", help="A local LeRobot v3.0 dataset folder.")],
    experiment: Annotated[int, typer.Option("--experiment", min=1, help="Experiment id.")],
    round_index: Annotated[int, typer.Option("--round", min=0, help="Round the demos go into (0).")] = 0,
    mapping: Annotated[Path | None, typer.Option("--mapping", help="JSON file naming the dataset's state, action, "
                                                 "privileged and camera features.")] = None,
    resample: Annotated[bool, typer.Option(
        "--resample", help="Write a dataset of another frame rate at the control rate (each tick takes the newest "
                           "row at or before it); without it such a dataset is refused.")] = False,
    drop_unmapped_cameras: Annotated[bool, typer.Option(
        "--drop-unmapped-cameras", help="Import without the dataset's videos that no camera of ours takes; "
                                        "without it such a dataset is refused.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON on stdout.")] = False,
) -> None:
    """Import a LeRobot v3.0 dataset as demonstration episodes (all or nothing)."""
    from server.cli.progress import progress_bar
    from server.interop.lerobot_import import FeatureMapping, LeRobotImporter
    from storage.db import Database
    from storage.framestore import FrameStore

    settings = _settings()
    db = Database(settings.resolved_database_url)
    importer = LeRobotImporter(db, FrameStore(settings.frames_dir, chunk_size=settings.frame_chunk_size),
                               control_hz=settings.control_hz)
    try:
        feature_mapping = FeatureMapping.from_file(mapping) if mapping else None
        with progress_bar(Console(stderr=True), unit="frame") as bar:
            task = bar.add_task("import", total=None)
            summary = importer.import_dataset(
                directory, experiment, round_index=round_index, mapping=feature_mapping,
                progress=lambda done, total: bar.update(task, completed=done, total=total),
                drop_unmapped_cameras=drop_unmapped_cameras, resample=resample)
    except RacError as exc:
        err.print(f"error: {exc.message} (nothing was imported)", style="red", markup=False)
        raise typer.Exit(1) from None
    finally:
        db.dispose()
    if as_json:
        typer.echo(json.dumps({"episode_ids": list(summary.episode_ids), "frames": summary.frames,
                               "charged": summary.charged, "round_id": summary.round_id,
                               "seconds": round(summary.seconds, 3), "dropped_cameras": list(summary.dropped_cameras),
                               "resampled_from_fps": summary.resampled_from_fps}))
    else:
        typer.echo(f"{len(summary.episode_ids)} demo episodes, {summary.frames} frames, {summary.charged} "
                   f"charged to round {round_index}")
        if summary.dropped_cameras:
            typer.echo(f"left out the dataset's videos {', '.join(summary.dropped_cameras)} (--drop-unmapped-cameras)")
        if summary.resampled_from_fps is not None:
            typer.echo(f"resampled from {summary.resampled_from_fps:g} fps to {settings.control_hz:g} Hz (--resample)")
