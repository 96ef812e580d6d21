"""``rac store``: the frame store's forms (``status``) and compaction of camera JPEGs into video (``compact``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

app = typer.Typer(no_args_is_help=True)

err = Console(stderr=True, highlight=False, soft_wrap=True)

FramesDir = Annotated[
    Path | None,
    typer.Option("--frames-dir", help="Frame store folder (default: the one in RAC_DATA_DIR).", show_default=False),
]


def _store(frames_dir: Path | None):  # type: ignore[no-untyped-def]
    from server.settings import get_settings
    from storage.framestore import FrameStore

    root = frames_dir or get_settings().frames_dir
    if not root.is_dir():
        err.print(f"[red]error:[/red] no frame store at {root}")
        raise typer.Exit(1)
    return FrameStore(root)


def _mb(n: int) -> str:
    return f"{n / 1e6:,.1f} MB"


@app.command("status")
def status(
    frames_dir: FramesDir = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the figures as one JSON object.")] = False,
) -> None:
    """Episodes still in JPEG (pending compaction) and in video, their images and bytes."""
    from storage.compaction import store_status

    s = store_status(_store(frames_dir))
    if as_json:
        typer.echo(json.dumps(s.as_dict()))
        return
    typer.echo(f"pending: {s.episodes_jpeg} episodes in JPEG, {s.images_jpeg:,} images, {_mb(s.bytes_jpeg)}")
    ratio = f" ({s.bytes_video_before / s.bytes_video:.1f}x smaller)" if s.bytes_video else ""
    typer.echo(f"video:   {s.episodes_video} episodes, {s.images - s.images_jpeg:,} images, "
               f"{_mb(s.bytes_video)}, were {_mb(s.bytes_video_before)} in JPEG{ratio}")


@app.command("compact")
def compact(
    frames_dir: FramesDir = None,
    episode: Annotated[int | None, typer.Option("--episode", min=0, help="Only this episode.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")] = False,
) -> None:
    """Turn committed episodes' camera JPEGs into video now (what `rac serve` and `rac worker` do in the
    background), with a progress bar of images."""
    from server.cli.progress import progress_bar
    from storage.compaction import CompactionStopped, Transcoder, recover_compactions

    store = _store(frames_dir)
    for leftover in recover_compactions(store):
        err.print(f"episode {leftover.episode_id}: removed what an interrupted compaction left "
                  f"({', '.join(leftover.dropped_files)})")
    transcoder = Transcoder(store)
    pending = transcoder.pending()
    if episode is not None:
        if store.manifest(episode) is None:
            err.print(f"[red]error:[/red] episode {episode} has no committed frames in {store.root}")
            raise typer.Exit(1)
        pending = [e for e in pending if e == episode]
    total_images = 0
    for episode_id in pending:
        reader = store.reader(episode_id)
        total_images += sum(int((reader.picture_index(c) >= 0).sum()) for c in reader.cameras)
    results = []
    try:
        with progress_bar(Console(stderr=True), unit="image") as bar:
            task = bar.add_task("compacting", total=total_images)
            for episode_id in pending:
                result = transcoder.compact(episode_id, on_image=lambda n: bar.advance(task, n))
                if result is not None:
                    results.append(result)
    except (KeyboardInterrupt, CompactionStopped):
        err.print("interrupted: the episode in progress stays JPEG")
        raise typer.Exit(130) from None
    before = sum(r.bytes_before for r in results)
    after = sum(r.bytes_after for r in results)
    images = sum(r.images for r in results)
    seconds = sum(r.seconds for r in results)
    body = {"episodes": len(results), "images": images, "bytes_before": before, "bytes_after": after,
            "seconds": round(seconds, 3), "images_per_s": round(images / seconds, 1) if seconds else 0.0,
            "psnr_min_db": min((r.psnr_min_db for r in results), default=None),
            "failed": {str(k): v for k, v in transcoder.failures.items()}}
    if as_json:
        typer.echo(json.dumps(body))
    else:
        typer.echo(f"compacted {len(results)} episodes, {images:,} images: {_mb(before)} -> {_mb(after)}"
                   + (f", {body['images_per_s']:,.0f} images/s" if seconds else ""))
    for episode_id, why in transcoder.failures.items():
        err.print(f"[red]error:[/red] episode {episode_id} stays JPEG: {why}")
    if transcoder.failures:
        raise typer.Exit(1)
