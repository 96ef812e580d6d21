"""``rac heatmap build`` / ``rac heatmap show``: guidance heatmaps from a round's demos, as artifacts and PNGs."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from rac_core.backend import ARMS
from rac_core.errors import RacError
from rac_core.vocabulary import HeatmapTracker

app = typer.Typer(no_args_is_help=True)

err = Console(stderr=True, highlight=False, soft_wrap=True)


def _service():  # type: ignore[no-untyped-def]
    from server.cli.serve import load_settings, prepare_database
    from server.services.heatmaps import HeatmapService

    settings = load_settings()
    prepare_database(settings)
    return HeatmapService.from_settings(settings)


@app.command("build")
def build(
    experiment: Annotated[int, typer.Option("--experiment", min=1, help="Experiment id.")],
    round_index: Annotated[int, typer.Option("--round", min=0, help="Round whose complete demo episodes are used.")] = 0,
    tracker: Annotated[HeatmapTracker, typer.Option("--tracker", help="sim: exact projection of the recorded tool positions; sam2: SAM2 video tracking of the overhead images.")] = HeatmapTracker.SIM,
    checkpoint: Annotated[Path | None, typer.Option("--checkpoint", help="sam2: local checkpoint file (default RAC_SAM2_CHECKPOINT; nothing is downloaded).")] = None,
    random_weights: Annotated[bool, typer.Option("--random-weights", help="sam2: randomly initialised weights instead of a checkpoint (tests the code path; tracks mean nothing).")] = False,
    stride: Annotated[int, typer.Option("--stride", min=1, help="Track every N-th frame (sam2: every N-th stored overhead image).")] = 1,
    sigma: Annotated[float, typer.Option("--sigma", min=0.0, help="Gaussian smoothing of the visit counts (pixels).")] = 6.0,
    sam2_size: Annotated[int | None, typer.Option("--sam2-size", min=64, help="sam2: model input resolution (pixels, multiple of 16); default the config's 1024.")] = None,
    device: Annotated[str | None, typer.Option("--device", help="sam2: torch device (default cuda when present, else cpu).")] = None,
    episodes: Annotated[list[int] | None, typer.Option("--episode", help="Only these demo episodes of the round (repeatable).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the heatmap's row as JSON on stdout.")] = False,
) -> None:
    """Build a guidance heatmap from a round's demos, store it as an artifact and print what went in."""
    from server.cli.progress import progress_bar
    from server.services.heatmaps import BuildRequest, BuildStep

    service = _service()
    try:
        request = BuildRequest(
            round_index=round_index,
            tracker=tracker,
            stride=stride,
            sigma_px=sigma,
            episode_ids=tuple(episodes) if episodes else None,
            checkpoint=checkpoint,
            random_weights=random_weights,
            sam2_image_size=sam2_size,
            device=device,
        )
        # on stderr, like every message of this command: stdout holds only the path or the JSON row; a
        # console of this call's own sees whether stderr is a terminal now, not when the module was imported
        with progress_bar(Console(stderr=True), unit="frame") as bar:
            ep_task = bar.add_task("episodes", total=None, unit="episode")
            fr_task = bar.add_task(f"frames ({tracker.value})", total=None)

            started = time.perf_counter()
            frames_before: dict[int, int] = {}  # frames of each episode before the current one

            def on_step(step: BuildStep) -> None:
                # fractional: the build's rate and time left move with every frame, not once an episode
                done = step.episode_index + step.frames_done / max(1, step.frames_total)
                bar.update(ep_task, total=step.episodes, completed=done)
                # the frame rate is the build's (the sim tracker reports an episode's frames all at once)
                frames_before[step.episode_index] = step.frames_total
                frames = sum(n for k, n in frames_before.items() if k < step.episode_index) + step.frames_done
                bar.update(fr_task, total=step.frames_total, completed=step.frames_done,
                           description=f"episode {step.episode_id} ({tracker.value})",
                           per_s=frames / max(time.perf_counter() - started, 1e-6))

            info = service.build(experiment, request, progress=on_step)
    except RacError as exc:
        err.print(f"[red]error:[/red] {exc.message}")
        raise typer.Exit(1) from None
    finally:
        service.db.dispose()
    p = info.params
    if as_json:
        typer.echo(json.dumps({
            "id": info.id, "experiment_id": info.experiment_id, "round_id": info.round_id,
            "round_index": info.round_index, "tracker": info.tracker.value, "params": p, "path": info.path,
            "created_at": info.created_at.isoformat(),
        }, indent=2))
        return
    err.print(
        f"heatmap {info.id} of experiment {info.experiment_id}, round {info.round_index} ({info.tracker.value} tracker): "
        f"{p['episodes']} episodes, {p['frames']} frames, sub-tasks {p['subtasks']}, "
        f"{p['image_size'][1]}x{p['image_size'][0]} px, built in {p['build_s']:.1f} s"
    )
    typer.echo(str(service.artifacts_dir / info.path))


@app.command("show")
def show(
    experiment: Annotated[int, typer.Option("--experiment", min=1, help="Experiment id.")],
    out: Annotated[Path, typer.Option("--out", help="PNG file to write.")],
    subtask: Annotated[int | None, typer.Option("--subtask", min=0, help="Sub-task index (default all pooled).")] = None,
    round_index: Annotated[int | None, typer.Option("--round", min=0, help="Newest heatmap of this round (default any).")] = None,
    heatmap_id: Annotated[int | None, typer.Option("--heatmap", min=1, help="This heatmap id instead of the newest.")] = None,
    overlay: Annotated[bool, typer.Option("--overlay/--no-overlay", help="Blend onto the stored overhead frame, or the bare colour map.")] = True,
    opacity: Annotated[float, typer.Option("--opacity", min=0.0, max=1.0, help="Weight of the colour map at the hottest pixel.")] = 0.6,
    gripper: Annotated[str | None, typer.Option("--gripper", help=f"Only one gripper's map: {', '.join(ARMS)}.")] = None,
    scale: Annotated[int, typer.Option("--scale", min=1, max=16, help="Enlarge the image this many times (nearest pixel).")] = 1,
) -> None:
    """Write a heatmap of an experiment as a PNG (overlay on the stored overhead frame by default)."""
    import cv2

    from rac_core.heatmap import encode_png

    if gripper is not None and gripper not in ARMS:
        err.print(f"[red]error:[/red] gripper must be one of {list(ARMS)}, got {gripper!r}")
        raise typer.Exit(2)
    service = _service()
    try:
        info, image = service.image(
            experiment, subtask=subtask, overlay=overlay, opacity=opacity, gripper=gripper,
            round_index=round_index, heatmap_id=heatmap_id,
        )
    except RacError as exc:
        err.print(f"[red]error:[/red] {exc.message}")
        raise typer.Exit(1) from None
    finally:
        service.db.dispose()
    if scale > 1:
        image = cv2.resize(image, (image.shape[1] * scale, image.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(encode_png(image))
    what = "all sub-tasks" if subtask is None else f"sub-task {subtask}"
    err.print(f"heatmap {info.id} ({info.tracker.value}, round {info.round_index}), {what}: "
              f"{image.shape[1]}x{image.shape[0]} px -> {out}")
