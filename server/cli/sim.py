"""``rac sim``: run the scripted expert headless, and render camera strips of an expert episode."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from rac_core.station import EPISODE_LIMIT_S

app = typer.Typer(no_args_is_help=True)


def _console() -> Console:
    return Console(highlight=False, soft_wrap=True)


@app.command("expert")
def expert(
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Number of episodes.")] = 10,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the first episode; episode i uses seed + i.")] = 0,
    noise: Annotated[float, typer.Option("--noise", min=0.0, max=3.0, help="Expert noise (0 none, 1 default for demos).")] = 0.0,
    control_hz: Annotated[float, typer.Option("--control-hz", min=1.0, max=1000.0, help="Control rate (Hz).")] = 60.0,
    max_seconds: Annotated[float, typer.Option("--max-seconds", min=1.0, help="Time limit per episode (sim s).")] = EPISODE_LIMIT_S,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
) -> None:
    """Run the scripted expert headless; print per-episode progress, success, length and the aggregate."""
    from rac_core.evaluation import wilson_interval
    from rac_core.sim import SimBackend, SimConfig, run_episode

    console = _console()
    backend = SimBackend(SimConfig(control_hz=control_hz, episode_seconds=max_seconds))
    backend.connect()
    results = []
    t0 = time.perf_counter()
    try:
        for i in range(episodes):
            r = run_episode(backend, seed + i, noise=noise, max_seconds=max_seconds)
            results.append(r)
            if not as_json:
                status = "[green]success[/green]" if r.success else f"[red]failure[/red] ({r.failure_reason or 'time limit'})"
                console.print(
                    f"episode {i:3d}  seed {r.seed:6d}  progress {r.progress}/3  ticks {r.ticks:5d}  "
                    f"({r.seconds:5.1f} s)  {status}"
                )
    finally:
        backend.close()
    wall = time.perf_counter() - t0
    n_ok = sum(r.success for r in results)
    success = wilson_interval(n_ok, len(results))
    summary = {
        "episodes": len(results),
        "seed": seed,
        "noise": noise,
        "success_rate": n_ok / len(results),
        "success_ci95": [round(success.low, 6), round(success.high, 6)],
        "mean_progress": sum(r.progress for r in results) / len(results),
        "mean_ticks": sum(r.ticks for r in results) / len(results),
        "episodes_per_minute": 60.0 * len(results) / wall if wall > 0 else None,
        "failures": {str(r.seed): r.failure_reason or "time limit" for r in results if not r.success},
    }
    if as_json:
        summary["per_episode"] = [
            {"seed": r.seed, "success": r.success, "progress": r.progress, "ticks": r.ticks,
             "failure_reason": r.failure_reason, "subtask_ticks": list(r.subtask_ticks)}
            for r in results
        ]
        typer.echo(json.dumps(summary))
    else:
        console.print(
            f"success {n_ok}/{len(results)} = {summary['success_rate']:.1%} "
            f"(95% CI {success.low:.1%}-{success.high:.1%}), "
            f"mean progress {summary['mean_progress']:.2f}/3, mean length {summary['mean_ticks']:.0f} ticks, "
            f"{summary['episodes_per_minute']:.1f} episodes/min"
        )


@app.command("render")
def render(
    out: Annotated[Path, typer.Option("--out", help="PNG file to write.")],
    seed: Annotated[int, typer.Option("--seed", help="Episode seed.")] = 0,
    moments: Annotated[int, typer.Option("--moments", min=1, max=12, help="Rows: moments of the episode.")] = 5,
    size: Annotated[int, typer.Option("--size", min=64, max=640, help="Square image size per camera (pixels).")] = 224,
    noise: Annotated[float, typer.Option("--noise", min=0.0, max=3.0, help="Expert noise.")] = 0.0,
) -> None:
    """Write a strip of the three camera views (columns) at a few moments of an expert episode (rows)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import cv2
    import numpy as np

    from rac_core.sim import ScriptedExpert, SimBackend, SimConfig, run_episode
    from rac_core.sim.scene import CAMERAS

    console = _console()
    # First pass headless to learn the episode's length, then replay it with cameras (same seed: same episode).
    with SimBackend(SimConfig()) as probe:
        length = run_episode(probe, seed, noise=noise).ticks
    picks = sorted({int(round(x)) for x in np.linspace(0, length, moments)})
    rows = []
    cfg = SimConfig(cameras=CAMERAS, image_size=(size, size), sync_images=True)
    try:
        backend = SimBackend(cfg)
        backend.connect()
    except Exception as exc:  # noqa: BLE001 - the CLI's edge
        console.print(f"[red]cannot render[/red]: {type(exc).__name__}: {exc}")
        raise typer.Exit(2) from None
    try:
        obs = backend.reset(seed)
        expert_ = ScriptedExpert(backend, noise=noise, seed=seed + 1_000_003)
        for t in range(length + 1):
            if t in picks:
                obs = backend.observe()
                row = np.concatenate([obs.images[c] for c in CAMERAS], axis=1).copy()
                ts = backend.task_state()
                label = f"t={obs.t_sim:5.2f}s  progress {ts.progress}/3"
                cv2.putText(row, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
                rows.append(row)
            if t < length:
                backend.act(expert_.act(obs))
                obs = backend.observe(images=False)
    finally:
        backend.close()
    img = np.concatenate(rows, axis=0)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), img[:, :, ::-1]):
        console.print(f"[red]cannot write {out}[/red]")
        raise typer.Exit(2)
    console.print(f"wrote {out} ({img.shape[1]}x{img.shape[0]}): columns {', '.join(CAMERAS)}; rows at ticks {picks}")
