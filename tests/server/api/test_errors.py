"""The error mapping: domain errors to status codes, and odd inputs that must not become 500s."""

from __future__ import annotations

import pytest

from rac_core.errors import Conflict, InvalidInput, NotFound, PermissionDenied, RacError
from server.api.errors import json_safe, status_for
from storage.framestore import FrameIndexOutOfRange, UnknownCamera, WriterAlive


@pytest.mark.parametrize(
    ("exc", "status"),
    [
        (NotFound("x"), 404),
        (Conflict("x"), 409),
        (InvalidInput("x"), 422),
        (PermissionDenied("x"), 403),
        (FrameIndexOutOfRange("x"), 404),
        (UnknownCamera("x"), 422),
        (WriterAlive("x"), 409),
        (RacError("x"), 400),
    ],
)
def test_domain_errors_map_by_their_base_class(exc, status):
    assert status_for(exc) == status


def test_json_safe_makes_any_echoed_input_renderable():
    assert json_safe({"a": float("inf"), "b": [b"\xff\xfe", 1.5], 3: ValueError("boom")}) == {
        "a": "inf",
        "b": ["\ufffd\ufffd", 1.5],
        "3": "boom",
    }


@pytest.mark.parametrize(
    ("content", "content_type", "status"),
    [
        (b"\xff\xfe\x00", "application/octet-stream", 415),  # not JSON: the body guard's 415
        (b"\xff\xfe\x00", "text/plain", 415),
        (b"[1, 2]", "application/json", 422),
        (b'{"name": "t", "subtasks": ["a"], "description": 1e999}', "application/json", 422),
        (b"", "application/json", 422),
    ],
)
def test_odd_bodies_are_refused_without_a_server_error(supervisor, content, content_type, status):
    r = supervisor.post("/tasks", content=content, headers={"Content-Type": content_type})
    assert r.status_code == status, r.text
    if status == 422:
        assert r.json()["message"].startswith("invalid request")
    else:
        assert content_type in r.json()["message"]


def test_unknown_paths_and_methods_keep_the_error_shape(supervisor):
    missing = supervisor.get("/no-such-thing")
    assert missing.status_code == 404 and missing.json()["error"] == "NotFound"
    wrong = supervisor.request("DELETE", "/tasks")
    assert wrong.status_code == 405 and wrong.json()["message"]


def test_a_constraint_violation_that_slips_past_the_checks_is_a_conflict(api_db, supervisor):
    from storage.models import Task
    from storage.repositories.common import flush

    assert supervisor.post("/tasks", json={"name": "raced", "subtasks": ["a"]}).status_code == 201
    with pytest.raises(Conflict, match="raced"):
        with api_db.session() as s:
            s.add(Task(name="raced", subtasks=["b"]))
            flush(s, "task 'raced'")
    assert supervisor.get("/tasks").json()["total"] == 1
