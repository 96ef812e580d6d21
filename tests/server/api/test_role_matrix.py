"""Every route under /api/v1 against every kind of caller: no token and a bad token get 401,
a role below the route's minimum gets 403, the others succeed."""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest
from fastapi.routing import APIRoute

from rac_core.vocabulary import ROLE_RANK, Role
from server.api.routes import ROUTERS as ROUTERS_OF_THE_API
from server.api.routes import station_control
from tests.server.conftest import API, World

RANK = {"operator": 0, "supervisor": 1, "admin": 2, "bootstrap": 2}
CALLERS = ("none", "bad", "operator", "supervisor", "admin", "bootstrap")


@dataclass(frozen=True)
class Route:
    """One route, the least role allowed on it, its success status, and how to make its inputs."""

    method: str
    path: str  # template, "{id}" is filled by ``setup``
    min_role: str | None  # None: no token needed
    ok: int
    setup: Callable[[World, Any], dict[str, Any]] = lambda w, app: {}


def _uniq(w: World, prefix: str) -> str:
    return f"{prefix}-{w._n()}"


def _frames_episode(w: World, app: Any) -> dict[str, Any]:
    episode_id = w.episode()
    w.frames(app.state.frames, episode_id, n=3)
    return {"id": episode_id}


def _excluded_episode(w: World, app: Any) -> dict[str, Any]:
    from storage.repositories import episodes

    episode_id = w.episode()
    with w.db.session() as s:
        episodes.exclude_episode(s, episode_id, reason="shaky camera")
    return {"id": episode_id}


def _heatmap_experiment(w: World, app: Any, *, built: bool = True) -> dict[str, Any]:
    from server.services.heatmaps import HeatmapService
    from tests.server.services.test_heatmaps import record_demo

    exp_id = w.experiment(round_budget=1_000_000)
    record_demo(w.db, app.state.frames, w.collecting_round(exp_id, index=0), seed=0)
    if built:
        HeatmapService.from_settings(app.state.settings, db=app.state.db, store=app.state.frames).build(exp_id)
    return {"id": exp_id}


def _study(w: World, app: Any) -> dict[str, Any]:
    """A study report in the DB (its numbers do not matter here: tests/server/api/test_routes_studies.py)."""
    from storage.repositories import studies

    name = _uniq(w, "study")
    report = {"study": name, "config": {"name": name, "arms": ["rac"]}, "experiments": {}, "rows": [],
              "findings": [], "figures": {}}
    with w.db.session() as s:
        studies.upsert_report(s, name, report, complete=False)
    return {"id": name}


# Routers whose role rules depend on live state, with the test that covers them instead.
COVERED_ELSEWHERE = {
    id(station_control.router): "tests/server/station/test_station_live.py (operators drive only their own station)",
}

ROUTES: list[Route] = [
    Route("GET", "/experiments/{id}/heatmap.png", "operator", 200, _heatmap_experiment),
    Route("GET", "/experiments/{id}/heatmaps", "operator", 200, lambda w, a: {"id": w.experiment()}),
    Route("POST", "/experiments/{id}/heatmaps", "supervisor", 201,
          lambda w, a: {**_heatmap_experiment(w, a, built=False), "json": {}}),
    Route("GET", "/health", None, 200),
    Route("GET", "/tasks", "operator", 200),
    Route("POST", "/tasks", "supervisor", 201, lambda w, a: {"json": {"name": _uniq(w, "t"), "subtasks": ["a", "b"]}}),
    Route("GET", "/tasks/{id}", "operator", 200, lambda w, a: {"id": w.task()}),
    Route("PATCH", "/tasks/{id}", "supervisor", 200, lambda w, a: {"id": w.task(), "json": {"description": "d"}}),
    Route("GET", "/experiments", "operator", 200),
    Route(
        "POST",
        "/experiments",
        "supervisor",
        201,
        lambda w, a: {
            "json": {"name": _uniq(w, "e"), "task_id": w.task(), "protocol": "rac", "round_budget": 10, "num_rounds": 1}
        },
    ),
    Route("GET", "/experiments/{id}", "operator", 200, lambda w, a: {"id": w.experiment()}),
    Route("PATCH", "/experiments/{id}", "supervisor", 200, lambda w, a: {"id": w.experiment(), "json": {"status": "finished"}}),
    Route("GET", "/experiments/{id}/rounds", "operator", 200, lambda w, a: {"id": w.experiment()}),
    Route("POST", "/experiments/{id}/rounds", "supervisor", 201, lambda w, a: {"id": w.experiment()}),
    Route("GET", "/rounds/{id}", "operator", 200, lambda w, a: {"id": w.collecting_round()}),
    Route("POST", "/rounds/{id}/close", "supervisor", 200, lambda w, a: {"id": w.collecting_round()}),
    Route("GET", "/rounds/{id}/budget", "operator", 200, lambda w, a: {"id": w.collecting_round()}),
    Route("GET", "/episodes", "operator", 200),
    Route("GET", "/episodes/{id}", "operator", 200, lambda w, a: {"id": w.episode()}),
    Route("GET", "/episodes/{id}/frames", "operator", 200, _frames_episode),
    Route("POST", "/episodes/{id}/exclude", "supervisor", 200, lambda w, a: {"id": w.episode(), "json": {"reason": "blurry"}}),
    Route("POST", "/episodes/{id}/include", "supervisor", 200, _excluded_episode),
    Route("GET", "/episodes/{id}/segments", "operator", 200, lambda w, a: {"id": w.episode()}),
    Route(
        "POST",
        "/episodes/{id}/segments",
        "operator",
        201,
        lambda w, a: {"id": w.episode(), "json": {"kind": "recovery", "first_frame": 2, "last_frame": 20}},
    ),
    Route("GET", "/segments/{id}", "operator", 200, lambda w, a: {"id": w.segment()}),
    Route("PATCH", "/segments/{id}", "operator", 200, lambda w, a: {"id": w.segment(), "json": {"kind": "correction"}}),
    Route("DELETE", "/segments/{id}", "operator", 204, lambda w, a: {"id": w.segment()}),
    Route("GET", "/checkpoints", "operator", 200),
    Route(
        "POST",
        "/checkpoints",
        "supervisor",
        201,
        lambda w, a: {"json": {"experiment_id": w.experiment(), "path": "artifacts/p.pt"}},
    ),
    Route("GET", "/checkpoints/{id}", "operator", 200, lambda w, a: {"id": w.checkpoint()}),
    Route("GET", "/training-jobs", "operator", 200),
    Route("POST", "/training-jobs", "supervisor", 201, lambda w, a: {"json": {"experiment_id": w.experiment()}}),
    Route("GET", "/training-jobs/{id}", "operator", 200, lambda w, a: {"id": w.job()}),
    Route("POST", "/training-jobs/{id}/cancel", "supervisor", 200, lambda w, a: {"id": w.job()}),
    Route("GET", "/evaluations", "operator", 200),
    Route("GET", "/evaluations/{id}", "operator", 200, lambda w, a: {"id": w.evaluation()}),
    Route("GET", "/stations", "operator", 200),
    Route("POST", "/stations", "supervisor", 201, lambda w, a: {"json": {"name": _uniq(w, "s")}}),
    Route("GET", "/stations/{id}", "operator", 200, lambda w, a: {"id": w.station()}),
    Route("PUT", "/stations/{id}/operator", "supervisor", 200, lambda w, a: {"id": w.station(), "json": {"user_id": w.operator_id}}),
    Route("GET", "/supervisor/overview", "supervisor", 200),
    Route("GET", "/studies", "operator", 200, _study),
    Route("GET", "/studies/{id}", "operator", 200, _study),
    Route("GET", "/users/me", "operator", 200),
    Route("GET", "/users", "admin", 200),
    Route("POST", "/users", "admin", 201, lambda w, a: {"json": {"name": _uniq(w, "u"), "role": "operator"}}),
    Route("GET", "/users/{id}", "admin", 200, lambda w, a: {"id": w.user()}),
    Route("PATCH", "/users/{id}", "admin", 200, lambda w, a: {"id": w.user(), "json": {"role": "supervisor"}}),
    Route("POST", "/users/{id}/tokens", "admin", 201, lambda w, a: {"id": w.user(), "json": {"name": "ci"}}),
    Route("GET", "/users/{id}/tokens", "admin", 200, lambda w, a: {"id": w.user()}),
    Route("POST", "/tokens/{id}/revoke", "admin", 200, lambda w, a: {"id": w.token(w.user())[0]}),
]


def expected_status(route: Route, caller: str) -> int:
    if route.min_role is None:
        return route.ok
    if caller in ("none", "bad"):
        return 401
    return route.ok if RANK[caller] >= RANK[route.min_role] else 403


def test_the_matrix_covers_every_route(openapi_doc):
    """Every route of the resource routers is listed above, and each is served by the app."""
    declared = {
        (method, _normalise(route.path))
        for router in ROUTERS_OF_THE_API
        if id(router) not in COVERED_ELSEWHERE
        for route in router.routes
        if isinstance(route, APIRoute)
        for method in route.methods
    }
    assert declared == {(r.method, _normalise(r.path)) for r in ROUTES}
    served = {
        (method.upper(), _normalise(path.removeprefix(API)))
        for path, operations in openapi_doc["paths"].items()
        for method in operations
    }
    assert declared <= served


def _normalise(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "{}", path)


def test_role_ranks_match_the_vocabulary():
    assert [RANK[r.value] for r in Role] == [ROLE_RANK[r] for r in Role]


@pytest.mark.parametrize("route", ROUTES, ids=lambda r: f"{r.method} {r.path}")
def test_route_by_caller(route: Route, app, api, callers, world):
    for caller in CALLERS:
        inputs = route.setup(world, app)
        path = route.path.format(id=inputs.get("id"))
        kwargs = {"json": inputs["json"]} if "json" in inputs else {}
        response = api.as_(callers.tokens[caller]).request(route.method, path, **kwargs)
        want = expected_status(route, caller)
        assert response.status_code == want, (caller, response.status_code, response.text)
        if want == 401:
            assert response.headers["www-authenticate"] == "Bearer"
            assert "token" in response.json()["message"]
        if want == 403:
            assert route.min_role in response.json()["message"]
