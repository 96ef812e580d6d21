"""A representative slice of the API on both backends (SQLite and PostgreSQL): the full route
matrix runs on SQLite; this checks the parts where the database engine matters."""

from __future__ import annotations

import pytest

from server.api.app import create_app
from tests.server.conftest import ADMIN_TOKEN, Api, World, make_callers, make_settings


@pytest.fixture
def backend_app(tmp_path, db_url):
    application = create_app(make_settings(tmp_path / "data", db_url))
    try:
        yield application
    finally:
        application.state.db.dispose()


def test_representative_flow_on_each_backend(backend_app):
    db = backend_app.state.db
    callers = make_callers(db)
    world = World(db, operator_id=callers.user_ids["operator"])
    sup = Api(backend_app, callers.tokens["supervisor"])
    op = Api(backend_app, callers.tokens["operator"])

    assert Api(backend_app).get("/health").json()["database"] == ("sqlite" if db.is_sqlite else "postgresql")
    assert op.get("/tasks").status_code == 200 and Api(backend_app).get("/tasks").status_code == 401
    task = sup.post("/tasks", json={"name": "fold", "subtasks": ["grab", "fold"]})
    assert task.status_code == 201
    assert sup.post("/tasks", json={"name": "fold", "subtasks": ["x"]}).status_code == 409
    # a name longer than the column would be a database error on PostgreSQL: refused as 422 first
    assert sup.post("/tasks", json={"name": "n" * 200, "subtasks": ["x"]}).status_code == 422
    assert sup.post("/tasks", json={"name": "nul", "description": "a\u0000b", "subtasks": ["x"]}).status_code == 422
    exp = sup.post(
        "/experiments",
        json={"name": "fold-rac", "task_id": task.json()["id"], "protocol": "rac", "round_budget": 200, "num_rounds": 2},
    ).json()
    r0 = sup.post(f"/experiments/{exp['id']}/rounds").json()
    assert sup.post(f"/rounds/{r0['id']}/close").status_code == 200
    assert sup.post(f"/rounds/{r0['id']}/close").status_code == 409
    r1 = sup.post(f"/experiments/{exp['id']}/rounds").json()
    episodes = [world.episode(round_id=r1["id"], length=120, human_frames=50) for _ in range(2)]
    summary = op.get(f"/rounds/{r1['id']}/budget").json()
    assert (summary["status"], summary["charged"], summary["overspend"]) == ("closed", 240, 40)
    listed = op.get("/episodes", params={"experiment_id": exp["id"], "limit": 1}).json()
    assert listed["total"] == 2 and [e["id"] for e in listed["items"]] == episodes[:1]
    seg = op.post(f"/episodes/{episodes[0]}/segments", json={"kind": "recovery", "first_frame": 70, "last_frame": 119})
    assert seg.status_code == 201
    assert op.post(
        f"/episodes/{episodes[0]}/segments", json={"kind": "correction", "first_frame": 100, "last_frame": 110}
    ).status_code == 409
    assert sup.post(f"/episodes/{episodes[1]}/exclude", json={"reason": "dropped object"}).status_code == 200
    assert op.get("/episodes", params={"excluded": "false"}).json()["total"] == 1
    job = sup.post("/training-jobs", json={"experiment_id": exp["id"], "round_id": r1["id"]}).json()
    assert sup.post(f"/training-jobs/{job['id']}/cancel").json()["status"] == "failed"
    admin = Api(backend_app, ADMIN_TOKEN)
    user = admin.post("/users", json={"name": "eve", "role": "operator"}).json()
    token = admin.post(f"/users/{user['id']}/tokens", json={"name": "pg"}).json()["token"]
    assert Api(backend_app, token).get("/users/me").json()["name"] == "eve"
    assert op.get("/episodes/2147483647").status_code == 404
    assert op.get("/episodes/2147483648").status_code == 422
