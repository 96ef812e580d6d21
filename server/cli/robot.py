"""``rac robot``: check the real station against its robot config (moves nothing), and home its arms."""

from __future__ import annotations

import itertools
import json
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.console import Console

app = typer.Typer(no_args_is_help=True)


def workspace_reach(config, arm: str) -> dict:
    """How much of the arm's workspace box its reach covers: corners beyond reach, farthest corner."""
    from rac_core.sim.env import SHOULDER_HEIGHT

    c = config.arm(arm)
    shoulder = np.array([0.0, 0.0, SHOULDER_HEIGHT])  # joint 2's axis in the arm's frame (m)
    corners = np.array(list(itertools.product(*zip(c.workspace.low, c.workspace.high, strict=True))))
    dist = np.linalg.norm(corners - shoulder, axis=1)
    return {
        "reach": c.reach,
        "corners_beyond_reach": int((dist > c.reach).sum()),
        "farthest_corner": float(dist.max()),
        "nearest_point": float(np.linalg.norm(np.clip(shoulder, c.workspace.low, c.workspace.high) - shoulder)),
    }


def measure_camera(name: str, cam, seconds: float) -> dict:
    """Open one camera, capture for ``seconds`` and report its fps and frame age; never raises."""
    import time

    from rac_core.errors import RacError
    from rac_core.robot.camera import open_camera

    try:
        camera = open_camera(name, cam)
        camera.start()
    except RacError as exc:
        return {"fps": None, "frame_age_ms": None, "error": str(exc)}
    try:
        first = camera.wait_for_frame(timeout=5.0)
        deadline = time.monotonic() + seconds
        ages = []
        while time.monotonic() < deadline:
            frame = camera.latest()
            ages.append((time.monotonic() - frame.t_capture) * 1000.0)
            time.sleep(1.0 / 60)  # sample as the 60 Hz control loop would read it
        error = camera.error if camera.latest().seq == first.seq else None
        return {"fps": round(camera.measured_fps(), 1), "frame_age_ms": round(float(np.median(ages)), 1),
                "error": error}
    except RacError as exc:
        return {"fps": None, "frame_age_ms": None, "error": str(exc)}
    finally:
        camera.stop()


def _load_config(console: Console, config_file: Path | None):
    """The robot config, or exit 2 with its error (which names the field)."""
    from rac_core.errors import RacError
    from rac_core.robot.config import load_robot_config

    try:
        return load_robot_config(config_file)
    except RacError as exc:
        console.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from None


@app.command("check")
def check(
    config_file: Annotated[Path | None, typer.Option("--config", help="Robot config (TOML); default $RAC_ROBOT_CONFIG.")] = None,
    stand_in: Annotated[bool, typer.Option("--stand-in", help="Use the MuJoCo stand-in for the xArm SDK.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of text.")] = False,
    camera_seconds: Annotated[float, typer.Option("--camera-seconds", min=0.2, help="How long each camera is measured (s).")] = 1.0,
) -> None:
    """Connect to both arms, print their state and the workspace against their reach, measure the cameras; moves nothing."""
    from rac_core.backend import ARMS
    from rac_core.errors import RacError
    from rac_core.robot.xarm import xarm_backend

    console = Console(highlight=False, soft_wrap=True)
    config = _load_config(console, config_file)
    # the cameras are measured one by one below, not started with the arms
    backend = xarm_backend(config.model_copy(update={"cameras": {}}), stand_in=stand_in)
    report: dict = {"stand_in": stand_in or config.stand_in, "arms": {}, "cameras": {}}
    ok = True
    try:
        backend.connect()
        for arm in ARMS:
            status = asdict(backend.arm_status(arm))
            status["workspace"] = workspace_reach(config, arm)
            report["arms"][arm] = status
            ok = ok and status["connected"] and not status["error_code"] and not status["warn_code"]
    except RacError as exc:
        report["error"] = str(exc)
        ok = False
    finally:
        backend.close()
    for name, cam in config.cameras.items():
        entry = {"kind": cam.kind, "device": cam.device, "serial": cam.serial,
                 "mode": f"{cam.width}x{cam.height}@{cam.fps}",
                 "calibrated": cam.intrinsics is not None and cam.extrinsics is not None}
        entry.update(measure_camera(name, cam, camera_seconds))
        ok = ok and entry["error"] is None
        report["cameras"][name] = entry
    if as_json:
        typer.echo(json.dumps(report))
    else:
        _print(console, report)
    if not ok:
        raise typer.Exit(1)


@app.command("home")
def home(
    config_file: Annotated[Path | None, typer.Option("--config", help="Robot config (TOML); default $RAC_ROBOT_CONFIG.")] = None,
    yes: Annotated[bool, typer.Option("--yes", help="Confirm: the arms really move.")] = False,
    stand_in: Annotated[bool, typer.Option("--stand-in", help="Use the MuJoCo stand-in for the xArm SDK.")] = False,
    clear_errors: Annotated[bool, typer.Option("--clear-errors", help="Clear controller errors and warnings first.")] = False,
) -> None:
    """Move both arms together to the config's home_joints at its max_joint_speed / max_joint_acc (needs --yes)."""
    from rac_core.backend import ARMS
    from rac_core.errors import RacError
    from rac_core.robot.xarm import xarm_backend

    console = Console(highlight=False, soft_wrap=True)
    config = _load_config(console, config_file)
    for arm in ARMS:
        c = config.arm(arm)
        q = ", ".join(f"{np.degrees(v):+.1f}" for v in c.home_joints)
        console.print(f"{arm:5s} {c.ip:15s} home ({q}) deg at {np.degrees(c.max_joint_speed):.0f} deg/s")
    if not yes:
        console.print("[yellow]nothing moved: both arms move to these poses at once; clear the space around "
                      "them and run again with --yes[/yellow]")
        raise typer.Exit(1)
    backend = xarm_backend(config.model_copy(update={"cameras": {}}), stand_in=stand_in)
    try:
        backend.connect()
        backend.move_home(clear_errors=clear_errors)
    except RacError as exc:
        console.print(f"[red]not home: {exc}[/red] (both arms stopped)")
        raise typer.Exit(1) from None
    finally:
        backend.close()
    console.print("both arms home and stopped; the station holds them until an operator presses Resume")


def _print(console: Console, report: dict) -> None:
    if report["stand_in"]:
        console.print("[yellow]stand-in: the MuJoCo scene, not real controllers[/yellow]")
    for arm, s in report["arms"].items():
        codes = "no error" if not (s["error_code"] or s["warn_code"]) else \
            f"[red]error {s['error_code']} warning {s['warn_code']}: {s['message']}[/red]"
        console.print(f"{arm:5s} {s['ip']:15s} {'connected' if s['connected'] else '[red]not connected[/red]'}  "
                      f"state {s['state']} mode {s['mode']}  {codes}")
        if s["connected"]:
            p = ", ".join(f"{v:+.3f}" for v in s["tool_position"])
            q = ", ".join(f"{np.degrees(v):+.1f}" for v in s["joints"])
            console.print(f"      tool ({p}) m  gripper {s['gripper_opening'] * 1000:.1f} mm  joints ({q}) deg")
        w = s["workspace"]
        reach = f"{w['corners_beyond_reach']} of 8 corners beyond reach {w['reach']:.2f} m " \
                f"(farthest {w['farthest_corner']:.2f} m)"
        console.print(f"      workspace: {reach}")
    if "error" in report:
        console.print(f"[red]{report['error']}[/red]")
    for name, cam in report["cameras"].items():
        seen = f"[red]{cam['error']}[/red]" if cam["error"] else \
            f"{cam['fps']} fps, newest frame {cam['frame_age_ms']} ms old when read"
        console.print(f"camera {name}: {cam['kind']} {cam['device'] or cam['serial']} {cam['mode']}"
                      f"{'' if cam['calibrated'] else ' (not calibrated)'}: {seen}")
