"""What ``rac serve`` runs: the API app, the simulated (or real xArm) station and the viser console, in one process."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from fastapi import FastAPI

from rac_core.robot.config import RobotConfig
from server.api.app import create_app as create_api_app, xarm_station_service
from server.settings import Settings, get_settings
from server.station.service import StationManager
from storage.db import Database
from storage.framestore import FrameStore

if TYPE_CHECKING:
    from server.services.heatmaps import HeatmapService

log = logging.getLogger(__name__)


def create_app(settings: Settings | None = None, robot: RobotConfig | None = None, stand_in: bool = False,
               transcoder: bool = False) -> FastAPI:
    """The API app for ``settings``; with ``RAC_SIM_STATION`` on, the sim station and the console too.

    ``robot``: run the real xArm station of that robot config (``rac serve --backend xarm``) with
    the console instead of the simulated one; ``stand_in``: on the SDK's MuJoCo stand-in.
    ``transcoder``: compact committed episodes' cameras into video in a background process
    (``rac serve`` with ``RAC_COMPACT_FRAMES`` on).
    """
    from server.services.transcoder import transcoder_service

    settings = settings or get_settings()
    background = (transcoder_service,) if transcoder else ()
    if robot is not None:
        return create_api_app(settings, services=(xarm_station_service(robot, stand_in=stand_in), console_service,
                                                  *background))
    services = (console_service,) if settings.sim_station else ()
    return create_api_app(settings, start_stations=settings.sim_station, services=(*services, *background))


def startup_banner(settings: Settings, *, console: bool, starting: str | None = None) -> list[str]:
    """What ``rac serve`` prints once it serves: where each page is and which token signs in.

    ``starting``: start-up is not over, this step (``StartupProgress.running``) is still starting;
    the first line says so and that the pages answer once it is done. The development admin token
    is public (it is refused off loopback), so it is shown; any other is a secret and only named.
    """
    from server.settings import DEFAULT_ADMIN_TOKEN

    host = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host
    base = f"http://{host}:{settings.port}"
    token = (f"{DEFAULT_ADMIN_TOKEN} (the development admin token)" if settings.admin_token == DEFAULT_ADMIN_TOKEN
             else "the RAC_ADMIN_TOKEN you set (admin)")
    lines = ["RaC is serving:" if starting is None else f"RaC is still starting {starting}; then it serves:"]
    if console:
        lines.append(f"  operator console  http://{host}:{settings.viser_port}")
    lines += [f"  supervisor page   {base}/supervisor",
              f"  VR headset page   {base}/vr",
              f"  REST API          {base}/api/v1 (docs: {base}/docs)",
              f"  sign in with      {token}; an operator's own: rac token create NAME"]
    return lines


@contextmanager
def console_service(app: FastAPI) -> Iterator[object]:
    """Run the operator console over ``app``'s stations while the app serves."""
    from server.api.routes.heatmaps import heatmap_service
    from webui.metrics import ConsoleCollector

    state = app.state
    # the API's own heatmap service: a heatmap built through POST /experiments/{id}/heatmaps shows
    # at once, one built by `rac heatmap build` within its refresh_s
    with state.startup.step("the operator console"):
        console = start_console(state.settings, state.db, state.frames, state.stations, heatmaps=heatmap_service(app))
    collector = ConsoleCollector(console)  # per-client camera publishing in GET /metrics
    state.metrics.registry.register(collector)
    try:
        yield console
    finally:
        state.metrics.registry.unregister(collector)
        console.stop()


def start_console(settings: Settings, db: Database, store: FrameStore, manager: StationManager, *,
                  heatmaps: HeatmapService | None = None):
    """Start the viser operator console and dashboard on ``settings.viser_port``.

    The overhead overlay shows the newest heatmap of the experiment a station records for (of any
    experiment before its first episode), asked of ``heatmaps`` on every frame: one built while
    the console runs (``rac heatmap build``, or the API) shows without a restart.
    """
    from server.services.heatmaps import HeatmapService
    from webui.console import ConsoleConfig, OperatorConsole

    heatmaps = heatmaps or HeatmapService.from_settings(settings, db=db, store=store)
    console = OperatorConsole(manager, db, store, settings, heatmaps=heatmaps,
                              config=ConsoleConfig(view_3d=settings.console_view_3d))
    console.start()
    log.info("operator console on http://%s:%s", settings.host, settings.viser_port)
    return console
