"""The ``rac`` command: the server's sub-commands (``server.cli``) plus ``rac serve``, which starts
the API with the simulated (or, ``--backend xarm``, the real) station and the operator console
(``rac_app.serve``)."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import typer

from server.cli import app
from server.cli.serve import err, load_settings, prepare_database, recover_crashed_episodes

if TYPE_CHECKING:
    from rac_core.robot.config import RobotConfig

Backend = Literal["sim", "xarm"]


@app.command("serve")
def serve(
    host: Annotated[str | None, typer.Option(help="Address to bind (default RAC_HOST, 127.0.0.1).", show_default=False)] = None,
    port: Annotated[int | None, typer.Option(help="Port to bind (default RAC_PORT, 8000).", show_default=False)] = None,
    backend: Annotated[Backend, typer.Option(help="Station to run: the simulator (sim-1) or the real xArm station (xarm-1).")] = "sim",
    robot_config: Annotated[Path | None, typer.Option(help="Robot config (TOML) for --backend xarm; default $RAC_ROBOT_CONFIG.", show_default=False)] = None,
    stand_in: Annotated[bool, typer.Option("--stand-in", help="--backend xarm on the MuJoCo stand-in for the xArm SDK (tests, demos).")] = False,
) -> None:
    """Run the REST API (docs at /docs); migrates the embedded SQLite database first."""
    import uvicorn

    from rac_app.serve import create_app

    settings = load_settings(host=host, port=port)
    robot = load_robot(robot_config) if backend == "xarm" else None
    prepare_database(settings)
    recover_crashed_episodes(settings)
    err.print(f"RaC API on http://{settings.host}:{settings.port}/api/v1 (docs: /docs), data in {settings.data_dir}")
    if robot is not None:
        err.print(f"xArm station xarm-1{' on the stand-in' if stand_in or robot.stand_in else ''}: "
                  "the arms are held until an operator presses Resume in the console")
    app = create_app(settings, robot=robot, stand_in=stand_in, transcoder=settings.compact_frames)
    server = uvicorn.Server(uvicorn.Config(app, host=settings.host, port=settings.port, log_level="info"))
    threading.Thread(target=announce_when_serving, args=(server, settings, robot is not None or settings.sim_station),
                     name="startup-banner", daemon=True).start()
    try:
        server.run()
    except KeyboardInterrupt:  # uvicorn re-raises the Ctrl-C it shut down on; as uvicorn.run, a clean exit
        pass


def announce_when_serving(server, settings, console: bool, poll_s: float = 0.2) -> None:  # type: ignore[no-untyped-def]
    """Print the start-up banner (``rac_app.serve.startup_banner``) once uvicorn says it serves: the
    last thing start-up prints, so it is what a newcomer reads."""
    from rac_app.serve import startup_banner

    while not server.started:
        if server.should_exit:
            return
        time.sleep(poll_s)
    err.print("\n".join(startup_banner(settings, console=console)), markup=False, highlight=False)


def load_robot(path: Path | None) -> RobotConfig:
    """The robot config for ``--backend xarm``; its error (naming the field) and exit 2 if invalid."""
    from rac_core.robot.config import RobotConfigError, load_robot_config

    try:
        return load_robot_config(path)
    except RobotConfigError as exc:
        err.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(2) from None


__all__ = ["app"]
