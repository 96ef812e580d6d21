"""Sub-task names must be unique, and the OpenAPI spec says so (schemathesis had sent duplicates)."""

from __future__ import annotations

from fastapi.testclient import TestClient

from server.api.app import create_app
from tests.server.conftest import ADMIN_TOKEN, make_settings


def test_the_spec_and_the_server_agree_that_subtasks_are_unique(tmp_path, sqlite_url):
    with TestClient(create_app(make_settings(tmp_path, sqlite_url))) as client:
        schemas = client.get("/openapi.json").json()["components"]["schemas"]
        assert schemas["TaskCreate"]["properties"]["subtasks"]["uniqueItems"] is True
        assert schemas["TaskUpdate"]["properties"]["subtasks"]["uniqueItems"] is True
        refused = client.post("/api/v1/tasks", json={"name": "t", "subtasks": ["a", "a"]},
                              headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})
        assert refused.status_code == 422 and "sub-task names must be unique" in refused.json()["message"]
