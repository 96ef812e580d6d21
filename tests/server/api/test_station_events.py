"""POST /stations/{id}/events: the OpenAPI schema names the operator events the server takes
(schemathesis ST202 had sent "000", which the schema allowed and the server refused)."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from tests.server.conftest import Api

OPERATOR_EVENTS = ["clutch_engage", "clutch_release", "mark_correcting", "end_intervention"]


def test_the_schema_names_the_operator_events(app):
    schema = TestClient(app).get("/openapi.json").json()["components"]["schemas"]["EventRequest"]
    assert schema["properties"]["event"]["enum"] == OPERATOR_EVENTS


@pytest.mark.parametrize("event", ["000", "task_success", "operator_abort", "CLUTCH_ENGAGE"])
def test_any_other_event_is_refused_with_the_allowed_names(supervisor: Api, world, event: str):
    refused = supervisor.post(f"/stations/{world.station()}/events", json={"event": event})
    assert refused.status_code == 422
    message = refused.json()["message"]
    assert f"got {event!r}" in message
    assert all(name in message for name in OPERATOR_EVENTS), message


@pytest.mark.parametrize("event", OPERATOR_EVENTS)
def test_every_event_of_the_schema_gets_past_the_check(supervisor: Api, world, event: str):
    station_id = world.station()
    answer = supervisor.post(f"/stations/{station_id}/events", json={"event": event})
    # no station process runs in this app: the event is taken, and the registered station is not live
    assert answer.status_code == 409
    assert answer.json()["message"] == f"station {station_id} is not live in this server"
