"""One APIRouter per resource, all mounted under ``/api/v1`` by ``server.api.app``.

Outside the prefix: ``station_control.ws_router`` (the websockets), ``vr.router`` (the WebXR page) and
``supervisor.page_router`` (the supervisor's page).
"""

from __future__ import annotations

from functools import cache

from fastapi import APIRouter

from server.api.routes import (
    checkpoints,
    episodes,
    evaluations,
    experiments,
    health,
    heatmaps,
    rounds,
    segments,
    station_control,
    stations,
    studies,
    supervisor,
    tasks,
    tokens,
    training_jobs,
    users,
)

API_PREFIX = "/api/v1"

ROUTERS: tuple[APIRouter, ...] = (
    health.router,
    tasks.router,
    experiments.router,
    heatmaps.router,
    rounds.router,
    episodes.router,
    segments.router,
    checkpoints.router,
    training_jobs.router,
    evaluations.router,
    stations.router,
    station_control.router,
    supervisor.router,
    studies.router,
    users.router,
    tokens.router,
)


@cache
def api_router() -> APIRouter:
    """All resource routers under ``/api/v1``: one router, built once and shared by every app.

    Including a router makes FastAPI build each of its routes' handlers (about 0.1 s of CPU for
    these); the resource routers are module-level already, so one parent for them lets every app
    of a process (the suite makes one per test) reuse that work. Nothing adds routes to it.
    """
    api = APIRouter(prefix=API_PREFIX)
    for router in ROUTERS:
        api.include_router(router)
    return api
