"""The FastAPI application factory.

``create_app(settings)`` builds the app around one Database and one FrameStore (kept in
``app.state``); routers live in ``server.routes``, error mapping in ``server.errors``.
The schema must already be at the migrations' head (``rac serve`` takes care of it).
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from server.errors import install_error_handlers
from server.routes import api_router, station_control
from server.routes.health import VERSION
from server.settings import Settings, get_settings
from server.station.service import StationManager
from webui.vr import router as vr_router
from storage.db import Database
from storage.framestore import FrameStore

DESCRIPTION = """\
Collection service for human-in-the-loop robot learning by Recovery and Correction (RaC).

Authenticate with `Authorization: Bearer <token>`. Roles: **operator** (record and label on
their station, read the rest), **supervisor** (tasks, experiments, rounds, curation, training,
checkpoints, stations), **admin** (users and tokens, and everything else).
Lists take `?offset=&limit=` (limit at most 500) and return `{items, total, offset, limit}`.
Errors carry a readable `message`: 401 no/unknown token, 403 wrong role, 404 unknown id,
409 conflicting state, 422 invalid input (naming the field).
"""


def create_app(settings: Settings | None = None, *, start_stations: bool = False) -> FastAPI:
    """Build the API app for ``settings`` (default: from the environment).

    ``start_stations``: bring up the simulated station (``sim-1``) when the app starts, as
    ``rac serve`` does when ``RAC_SIM_STATION`` is on. Live stations stop with the app.
    """
    settings = settings or get_settings()
    db = Database(settings.resolved_database_url)
    stations = StationManager()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        console = None
        if start_stations:
            from server.station.bootstrap import start_console, start_sim_station
            from webui.gizmo import GizmoTeleopDevice
            from server.station.bootstrap import WEBXR_TO_BASE
            from rac_core.se3 import SO3

            gizmo = GizmoTeleopDevice(headset_to_base=SO3.from_matrix(WEBXR_TO_BASE))
            start_sim_station(settings, db, app.state.frames, stations, gizmo=gizmo)
            console = start_console(settings, db, app.state.frames, stations, gizmo)
        try:
            yield
        finally:
            if console is not None:
                console.stop()
            stations.stop_all()
            db.dispose()

    app = FastAPI(
        title="RaC console API",
        version=VERSION,
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.db = db
    app.state.frames = FrameStore(settings.frames_dir, chunk_size=settings.frame_chunk_size)
    app.state.stations = stations
    install_error_handlers(app)
    app.include_router(api_router())
    app.include_router(station_control.ws_router)
    app.include_router(vr_router)
    return app
