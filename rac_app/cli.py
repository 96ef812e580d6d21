"""The ``rac`` command: the server's sub-commands (``server.cli``) plus ``rac serve``, which starts
the API with the simulated (or, ``--backend xarm``, the real) station and the operator console
(``rac_app.serve``)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import typer

from server.cli import app
from server.cli.serve import err, load_settings, prepare_database, recover_crashed_episodes

if TYPE_CHECKING:
    import uvicorn

    from rac_core.robot.config import RobotConfig
    from server.api.startup import StartupProgress
    from server.settings import Settings

Backend = Literal["sim", "xarm"]
# a start-up not over this many seconds after "RaC API on ..." is announced early, naming the step
# still starting: on a loaded machine the station and the console take minutes, and silence reads as a hang
STARTUP_NOTICE_S = 15.0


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
    since = time.monotonic()
    if robot is not None:
        err.print(f"xArm station xarm-1{' on the stand-in' if stand_in or robot.stand_in else ''}: "
                  "the arms are held until an operator presses Resume in the console")
    app = create_app(settings, robot=robot, stand_in=stand_in, transcoder=settings.compact_frames)
    server = uvicorn.Server(uvicorn.Config(app, host=settings.host, port=settings.port, log_level="info"))
    threading.Thread(target=announce_when_serving,
                     args=(server, settings, robot is not None or settings.sim_station, app.state.startup),
                     kwargs={"since": since}, name="startup-banner", daemon=True).start()
    try:
        server.run()
    except KeyboardInterrupt:  # uvicorn re-raises the Ctrl-C it shut down on; as uvicorn.run, a clean exit
        pass


def announce_when_serving(server: uvicorn.Server, settings: Settings, console: bool, startup: StartupProgress, *,
                          since: float | None = None, notice_after_s: float = STARTUP_NOTICE_S, poll_s: float = 0.2,
                          say: Callable[[str], None] | None = None) -> None:
    """Print the start-up banner (``rac_app.serve.startup_banner``) once uvicorn says it serves: the
    last thing start-up prints, so it is what a newcomer reads.

    Uvicorn serves only once the app's lifespan has started the station and the console. A start-up
    not over ``notice_after_s`` after ``since`` (``time.monotonic()``; default: now) prints the
    banner early, headed by the step still starting (``startup.running()``), then a line each time
    another step starts, and the banner again once it serves. Silent after a step failed (start-up
    says why and exits); a Ctrl-C or SIGTERM during start-up, which uvicorn acts on only once
    start-up is over, is answered at once. ``say``: where the text goes (default: stderr).
    """
    from rac_app.serve import startup_banner

    say = say or (lambda text: err.print(text, markup=False, highlight=False))
    since = time.monotonic() if since is None else since
    announced: str | None = None  # the step the last notice named (None: no notice yet)
    while not server.started:
        if startup.failed() is not None:
            return
        running = startup.running()
        if server.should_exit:
            say(f"rac serve stops once start-up is over{f' (now starting {running})' if running else ''}")
            return
        if announced is None and time.monotonic() - since >= notice_after_s:
            announced = running or "the API"  # between named steps: uvicorn itself
            say("\n".join(startup_banner(settings, console=console, starting=announced)))
        elif announced is not None and running is not None and running != announced:
            announced = running
            say(f"RaC is still starting {running}")
        time.sleep(poll_s)
    say("\n".join(startup_banner(settings, console=console)))


def load_robot(path: Path | None) -> RobotConfig:
    """The robot config for ``--backend xarm``; its error (naming the field) and exit 2 if invalid."""
    from rac_core.robot.config import RobotConfigError, load_robot_config

    try:
        return load_robot_config(path)
    except RobotConfigError as exc:
        err.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(2) from None


__all__ = ["app"]
