"""The supervisor's full-width page, ``GET /supervisor``, and the overview it polls.

The page (``server/api/static/supervisor.html`` and ``supervisor.js``) is served to anyone, like
``/vr``: it holds no data. It signs in with an API token (pasted, or handed over in the link's
``#token=`` fragment by the console, which never reaches a server or a log) and polls
``GET /api/v1/supervisor/overview`` with it; that route lets supervisors and admins through and
refuses operators with a 403 saying so, which the page shows in place of any data. Figures are
drawn on canvases in the browser, downloadable as PNG, with their numbers as CSV.
"""

from __future__ import annotations

from contextlib import nullcontext

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse

from rac_core.errors import NotFound
from server.api.deps import SessionDep, SettingsDep, Supervisor
from server.api.errors import ERROR_RESPONSES
from server.api.routes.vr import STATIC_DIR
from server.api.schemas.supervisor import Overview, Viewer
from server.api.supervisor import OverviewCache, admin_rows, curve_x_axis, now_utc, station_cards, viewer_sees_admin

router = APIRouter(prefix="/supervisor", tags=["supervisor"], responses=ERROR_RESPONSES)
page_router = APIRouter(tags=["supervisor"])

PAGE_FILES = {"supervisor.js": "text/javascript", "supervisor.css": "text/css"}


def overview_cache(request: Request) -> OverviewCache:
    """The app's shared cache of the overview's database part (made on first use)."""
    cache = getattr(request.app.state, "supervisor_cache", None)
    if cache is None:
        cache = request.app.state.supervisor_cache = OverviewCache()
    return cache


@router.get("/overview", response_model=Overview)
def overview(request: Request, session: SessionDep, settings: SettingsDep, principal: Supervisor) -> Overview:
    """Every station (live state, last minute of loop timing, trouble), experiment (rounds, jobs,
    evaluations, scaling curve) and study; users and tokens (metadata only) for an admin."""
    # the request's own transaction: on SQLite a second one would wait for this one's lock
    experiments, studies = overview_cache(request).get(lambda: nullcontext(session))
    users = tokens = None
    if viewer_sees_admin(principal):
        users, tokens = admin_rows(session)
    host = request.url.hostname or settings.host
    return Overview(
        generated_at=now_utc(), viewer=Viewer(name=principal.name, role=principal.role.value),
        console_url=f"{request.url.scheme}://{host}:{settings.viser_port}",
        stations=station_cards(session, getattr(request.app.state, "stations", None)),
        experiments=experiments, curve_x=curve_x_axis(experiments), studies=studies, users=users, tokens=tokens)


@page_router.get("/supervisor", include_in_schema=False)
def supervisor_page() -> FileResponse:
    """The supervisor's page."""
    return FileResponse(STATIC_DIR / "supervisor.html", media_type="text/html")


@page_router.get("/supervisor/{name}", include_in_schema=False)
def supervisor_file(name: str) -> FileResponse:
    """The page's script and style sheet."""
    if name not in PAGE_FILES:
        raise NotFound(f"no page file {name!r}; the page has {sorted(PAGE_FILES)}")
    return FileResponse(STATIC_DIR / name, media_type=PAGE_FILES[name])
