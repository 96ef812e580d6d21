"""Bearer tokens: only hashes stored, bootstrap admin, revoked and deactivated tokens refused."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from rac_core.vocabulary import Role
from server.api.auth import hash_token, new_token, principal_for_token
from storage.models import ApiToken
from storage.repositories import users
from tests.server.conftest import ADMIN_TOKEN


def test_missing_or_malformed_authorization_is_401_with_bearer_challenge(api):
    for headers in ({}, {"Authorization": "Basic dXNlcjpwdw=="}, {"Authorization": "Bearer"}, {"Authorization": "Bearer "}):
        r = api.get("/tasks", headers=headers)
        assert r.status_code == 401, headers
        assert r.headers["www-authenticate"] == "Bearer"
        assert r.json()["message"]


def test_bootstrap_admin_token_acts_as_admin_without_a_user_row(api):
    r = api.as_(ADMIN_TOKEN).get("/users/me")
    assert r.status_code == 200
    assert r.json() == {"user_id": None, "name": "bootstrap-admin", "role": "admin"}
    assert api.as_(ADMIN_TOKEN).post("/users", json={"name": "first", "role": "admin"}).status_code == 201
    assert api.as_(ADMIN_TOKEN + "x").get("/users/me").status_code == 401


def test_created_token_works_and_only_its_hash_is_stored(admin, api, api_db):
    user = admin.post("/users", json={"name": "bob", "role": "supervisor"}).json()
    created = admin.post(f"/users/{user['id']}/tokens", json={"name": "laptop"})
    assert created.status_code == 201
    token = created.json()["token"]
    me = api.as_(token).get("/users/me").json()
    assert me == {"user_id": user["id"], "name": "bob", "role": "supervisor"}
    with api_db.session() as s:
        row = s.scalars(select(ApiToken).where(ApiToken.id == created.json()["id"])).one()
        assert row.token_hash == hash_token(token) and token not in row.token_hash
        assert row.last_used_at is not None
    listed = admin.get(f"/users/{user['id']}/tokens").json()
    assert listed["total"] == 1 and "token" not in listed["items"][0]


def test_revoked_token_and_deactivated_user_get_401(admin, api, world):
    uid = world.user(Role.OPERATOR)
    token_id, token = world.token(uid)
    assert api.as_(token).get("/tasks").status_code == 200
    assert admin.post(f"/tokens/{token_id}/revoke").status_code == 200
    assert api.as_(token).get("/tasks").status_code == 401
    assert admin.post(f"/tokens/{token_id}/revoke").status_code == 409

    uid2 = world.user(Role.OPERATOR)
    _, token2 = world.token(uid2)
    assert admin.patch(f"/users/{uid2}", json={"is_active": False}).json()["is_active"] is False
    r = api.as_(token2).get("/tasks")
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert admin.post(f"/users/{uid2}/tokens", json={}).status_code == 409


def test_role_change_takes_effect_on_the_next_request(admin, api, world):
    uid = world.user(Role.OPERATOR)
    _, token = world.token(uid)
    body = {"name": "grasp", "subtasks": ["reach", "grasp"]}
    assert api.as_(token).post("/tasks", json=body).status_code == 403
    admin.patch(f"/users/{uid}", json={"role": "supervisor"})
    assert api.as_(token).post("/tasks", json=body).status_code == 201


def test_forbidden_request_changes_nothing(operator, supervisor):
    r = operator.post("/tasks", json={"name": "nope", "subtasks": ["a"]})
    assert r.status_code == 403
    assert "supervisor" in r.json()["message"] and r.json()["error"] == "PermissionDenied"
    assert supervisor.get("/tasks").json()["total"] == 0
    assert supervisor.get("/users").status_code == 403


def test_one_function_turns_a_token_into_a_principal_for_api_websockets_and_console(sqlite_db):
    # (moved from the console's sign-in test: the console, the API and the websockets all call it)
    token = new_token()
    with sqlite_db.session() as s:
        uid = users.create_user(s, name="alice", role=Role.OPERATOR).id
        users.create_token(s, uid, token_hash=hash_token(token), name="t")
    principal = principal_for_token(token, ADMIN_TOKEN, sqlite_db.session)
    assert principal is not None and principal.user_id == uid and principal.role == Role.OPERATOR
    admin = principal_for_token(ADMIN_TOKEN, ADMIN_TOKEN, lambda: pytest.fail("the bootstrap token needs no lookup"))
    assert admin.role == Role.ADMIN and admin.user_id is None
    assert principal_for_token("rac_unknown", ADMIN_TOKEN, sqlite_db.session) is None
    assert principal_for_token("", ADMIN_TOKEN, sqlite_db.session) is None
    with sqlite_db.session() as s:
        assert users.find_active_token(s, hash_token(token)).last_used_at is None  # looked up, not touched
    assert principal_for_token(token, ADMIN_TOKEN, sqlite_db.session, touch=True) is not None
    with sqlite_db.session() as s:
        assert users.find_active_token(s, hash_token(token)).last_used_at is not None
        users.update_user(s, uid, is_active=False)
    assert principal_for_token(token, ADMIN_TOKEN, sqlite_db.session) is None  # a deactivated user
