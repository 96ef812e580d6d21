"""Stations (create, assign an operator) and users / tokens (admin)."""

from __future__ import annotations

import pytest


def test_create_station_and_assign_operator(supervisor, operator, world, callers):
    r = supervisor.post("/stations", json={"name": "sim-1"})
    assert r.status_code == 201 and (r.json()["backend"], r.json()["operator_id"]) == ("sim", None)
    station_id = r.json()["id"]
    assert supervisor.post("/stations", json={"name": "sim-1"}).status_code == 409
    assert supervisor.post("/stations", json={"name": "x", "backend": "cloud"}).status_code == 422

    op_id = callers.user_ids["operator"]
    assigned = supervisor.put(f"/stations/{station_id}/operator", json={"user_id": op_id})
    assert assigned.status_code == 200 and assigned.json()["operator_id"] == op_id
    assert operator.get(f"/stations/{station_id}").json()["operator_id"] == op_id
    assert supervisor.put(f"/stations/{station_id}/operator", json={"user_id": 999}).status_code == 404
    assert supervisor.put(f"/stations/{station_id}/operator", json={}).status_code == 422
    cleared = supervisor.put(f"/stations/{station_id}/operator", json={"user_id": None})
    assert cleared.json()["operator_id"] is None
    assert supervisor.put("/stations/999/operator", json={"user_id": op_id}).status_code == 404
    assert operator.get("/stations").json()["total"] == 1


def test_deactivated_user_cannot_be_assigned(admin, supervisor, world):
    uid = world.user()
    admin.patch(f"/users/{uid}", json={"is_active": False})
    r = supervisor.put(f"/stations/{world.station()}/operator", json={"user_id": uid})
    assert r.status_code == 409 and "deactivated" in r.json()["message"]


def test_admin_manages_users(admin):
    r = admin.post("/users", json={"name": "carol", "role": "supervisor"})
    assert r.status_code == 201 and r.json()["is_active"] is True
    uid = r.json()["id"]
    assert admin.post("/users", json={"name": "carol", "role": "operator"}).status_code == 409
    assert admin.get(f"/users/{uid}").json()["name"] == "carol"
    assert admin.patch(f"/users/{uid}", json={"role": "admin"}).json()["role"] == "admin"
    assert {u["name"] for u in admin.get("/users", params={"role": "admin"}).json()["items"]} == {"the-admin", "carol"}
    assert admin.get("/users").json()["total"] == 4
    assert admin.get("/users/999").status_code == 404
    assert admin.patch("/users/999", json={"role": "admin"}).status_code == 404


@pytest.mark.parametrize(
    ("body", "field"),
    [({"name": "dave", "role": "root"}, "body.role"), ({"role": "admin"}, "body.name"), ({"name": "a\nb", "role": "admin"}, "body.name")],
)
def test_invalid_user_is_422(admin, body, field):
    r = admin.post("/users", json=body)
    assert r.status_code == 422 and field in r.json()["message"]


def test_tokens_of_unknown_users_are_404(admin):
    assert admin.post("/users/999/tokens", json={"name": "x"}).status_code == 404
    assert admin.get("/users/999/tokens").status_code == 404
    assert admin.post("/tokens/999/revoke").status_code == 404


@pytest.mark.parametrize("change", [{"is_active": False}, {"role": "supervisor"},
                                    {"role": "operator", "is_active": False}])
def test_an_admin_cannot_deactivate_or_demote_themselves(admin, api, callers, change):
    me = callers.user_ids["admin"]
    assert api.as_(callers.tokens["bootstrap"]).post("/users", json={"name": "bea", "role": "admin"}).status_code == 201
    r = admin.patch(f"/users/{me}", json=change)
    assert r.status_code == 409, r.text
    assert r.json()["error"] == "AdminLockout" and "their own account" in r.json()["message"]
    assert r.json()["context"] == {"user_id": me}
    assert admin.get(f"/users/{me}").json()["role"] == "admin"  # still active, still an admin: the token works


def test_the_last_active_admin_is_kept_whoever_asks(admin, api, callers):
    bootstrap = api.as_(callers.tokens["bootstrap"])
    only = callers.user_ids["admin"]
    for change in ({"is_active": False}, {"role": "operator"}):
        r = bootstrap.patch(f"/users/{only}", json=change)
        assert r.status_code == 409 and f"user {only} is the last active admin" in r.json()["message"], r.text
    assert (admin.get(f"/users/{only}").json()["is_active"], admin.get("/users/me").json()["role"]) == (True, "admin")
    bea = admin.post("/users", json={"name": "bea", "role": "admin"}).json()["id"]
    assert bootstrap.patch(f"/users/{only}", json={"role": "supervisor"}).json()["role"] == "supervisor"
    assert admin.get("/users").status_code == 403  # demoted by another, as intended
    r = bootstrap.patch(f"/users/{bea}", json={"is_active": False})
    assert r.status_code == 409 and "last active admin" in r.json()["message"]


def test_the_openapi_document_says_when_a_user_change_is_refused(openapi_doc):
    refused = openapi_doc["paths"]["/api/v1/users/{user_id}"]["patch"]["responses"]["409"]
    assert "last active admin" in refused["description"] and "themselves" in refused["description"]
    assert refused["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorBody"}
