"""The FastAPI application factory.

``create_app(settings)`` builds the app around one Database and one FrameStore (kept in
``app.state``); routers live in ``server.api.routes``, error mapping in ``server.api.errors``.
The schema must already be at the migrations' head (``rac serve`` takes care of it).
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable, Iterator, Sequence
from contextlib import AbstractContextManager, ExitStack, asynccontextmanager, contextmanager
from typing import TYPE_CHECKING, Any

from fastapi import FastAPI
from fastapi_offline import FastAPIOffline

from server.api.body_guard import BodyGuard
from server.api.errors import install_error_handlers
from server.api.log_redaction import install_token_redaction
from server.api.metrics import install_metrics
from server.api.routes import api_router, station_control, supervisor, vr
from server.api.routes.health import VERSION
from server.api.startup import StartupProgress
from server.settings import Settings, get_settings
from server.station.service import StationManager, StationService
from server.api.sockets import ObserverSlots
from storage.db import Database
from storage.framestore import FrameStore

if TYPE_CHECKING:
    from rac_core.robot.config import RobotConfig

DESCRIPTION = """\
Collection service for human-in-the-loop robot learning by Recovery and Correction (RaC).

Authenticate with `Authorization: Bearer <token>`. Roles: **operator** (record and label on
their station, read the rest), **supervisor** (tasks, experiments, rounds, curation, training,
checkpoints, stations), **admin** (users and tokens, and everything else).
Lists take `?offset=&limit=` (limit at most 500) and return `{items, total, offset, limit}`.
Errors carry a readable `message`: 401 no/unknown token, 403 wrong role, 404 unknown id,
409 conflicting state, 422 invalid input (naming the field).
"""


# something that runs beside the app while it serves: given the app, a context manager entered once
# the stations are up and left before they stop (the composition root adds the operator console)
AppService = Callable[[FastAPI], AbstractContextManager[Any]]


def create_app(
    settings: Settings | None = None, *, start_stations: bool = False, services: Sequence[AppService] = ()
) -> FastAPI:
    """Build the API app for ``settings`` (default: from the environment).

    ``start_stations``: bring up the simulated station (``sim-1``, with the desktop gizmo as an
    extra teleop device) when the app starts, as ``rac serve`` does when ``RAC_SIM_STATION`` is
    on. ``services`` run for the app's lifetime, after the stations start and stopped before them
    (``rac_app`` passes the viser console; the server itself knows no UI). Live stations stop with
    the app. ``app.state.startup`` (a ``StartupProgress``) names the slow start-up step running
    now: the station here, a service's own (``startup.step(...)`` in the service).
    """
    settings = settings or get_settings()
    db = Database(settings.resolved_database_url)
    stations = StationManager()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            with ExitStack() as running:
                if start_stations:
                    from server.station.bootstrap import SIM_STATION_NAME, start_sim_station

                    with app.state.startup.step(f"the simulated station {SIM_STATION_NAME}"):
                        start_sim_station(settings, db, app.state.frames, stations)  # with the desktop gizmo
                for service in services:
                    running.enter_context(service(app))
                yield
        finally:
            stations.stop_all()
            db.dispose()

    # /docs and /redoc load Swagger UI and ReDoc from files of an installed package, not a CDN,
    # and Swagger UI asks no online validator: they work on a machine without internet
    app = FastAPIOffline(
        swagger_ui_parameters={"validatorUrl": None},
        title="RaC console API",
        version=VERSION,
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    install_token_redaction()  # whoever starts uvicorn with this app, no token reaches its log
    app.state.settings = settings
    app.state.db = db
    app.state.frames = FrameStore(settings.frames_dir, chunk_size=settings.frame_chunk_size)
    app.state.stations = stations
    app.state.startup = StartupProgress()
    # the open /ws/station sockets, capped, and each station's one state feed they all read
    app.state.observers = ObserverSlots(settings.observers_per_user, settings.observers_per_station,
                                        hz=station_control.STATE_STREAM_HZ)
    install_error_handlers(app)
    app.add_middleware(BodyGuard, max_bytes=settings.max_body_bytes)
    app.include_router(api_router())
    app.include_router(station_control.ws_router)
    app.include_router(vr.router)
    app.include_router(supervisor.page_router)
    install_metrics(app)  # GET /metrics and the HTTP latency middleware
    return app


def xarm_station_service(config: RobotConfig, *, stand_in: bool = False) -> AppService:
    """An app service (``create_app(services=...)``) that runs the xArm station of ``config``.

    The station starts when the app starts, on the app's database, frame store and station manager,
    with the desktop gizmo beside the WebXR device, and stops with the app's other live stations.
    ``stand_in``: on the SDK's MuJoCo stand-in instead of real controllers. It lives here, not in
    ``server.station``, because it reads ``app.state``: the station knows nothing of the API.
    """

    @contextmanager
    def run(app: FastAPI) -> Iterator[StationService]:
        # the xArm backend (and pinocchio) loads only here
        from server.station.robot import XARM_STATION_NAME, start_xarm_station

        state = app.state
        with state.startup.step(f"the xArm station {XARM_STATION_NAME}"):
            service = start_xarm_station(state.settings, state.db, state.frames, state.stations, config,
                                         stand_in=stand_in)
        yield service

    return run
