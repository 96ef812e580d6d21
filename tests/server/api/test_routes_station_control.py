"""Driving a station that is registered but not live in this server is a 409 (the station exists,
its state refuses); only an unknown station id is a 404. The OpenAPI document says so on every
route (schemathesis ST302 had created a station and got a 404 for resuming it)."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from rac_core.vocabulary import MAX_INT32
from tests.server.conftest import ADMIN_TOKEN, Api

# every route that needs the station live, with a body that gets past validation
DRIVING = [
    ("post", "resume", None),
    ("post", "mark", None),
    ("post", "end-intervention", None),
    ("post", "abort", None),
    ("post", "events", {"event": "clutch_engage"}),
    ("post", "outcome", {"outcome": "success"}),
    ("post", "episodes", {"round_id": 1, "mode": "intervention"}),
    ("get", "state", None),
]


def test_resuming_a_station_just_created_is_a_409_not_a_404(supervisor: Api):
    created = supervisor.post("/stations", json={"name": "sim-9", "backend": "sim"})
    assert created.status_code == 201, created.text
    station_id = created.json()["id"]
    r = supervisor.post(f"/stations/{station_id}/resume")
    assert r.status_code == 409, r.text
    assert r.json()["error"] == "StationNotLive"
    assert r.json()["message"] == f"station {station_id} is not live in this server"
    assert supervisor.get(f"/stations/{station_id}").status_code == 200  # it does exist
    unknown = supervisor.post(f"/stations/{MAX_INT32}/resume")
    assert unknown.status_code == 404 and unknown.json()["error"] == "NotFound", unknown.text


@pytest.mark.parametrize(("method", "route", "body"), DRIVING, ids=[route for _, route, _ in DRIVING])
def test_every_driving_route_tells_not_live_from_unknown(supervisor: Api, world, method, route, body):
    station_id = world.station()
    kwargs = {"json": body} if body is not None else {}
    not_live = supervisor.request(method.upper(), f"/stations/{station_id}/{route}", **kwargs)
    assert not_live.status_code == 409 and "not live" in not_live.json()["message"], not_live.text
    unknown = supervisor.request(method.upper(), f"/stations/{MAX_INT32}/{route}", **kwargs)
    assert unknown.status_code == 404, unknown.text


@pytest.mark.parametrize(("method", "route"), [(m, r) for m, r, _ in DRIVING], ids=[r for _, r, _ in DRIVING])
def test_the_schema_publishes_what_404_and_409_mean_there(openapi_doc, method, route):
    responses = openapi_doc["paths"][f"/api/v1/stations/{{station_id}}/{route}"][method]["responses"]
    assert responses["404"]["description"].startswith("No station with this id")
    assert "registered but not live" in responses["409"]["description"]


@pytest.mark.parametrize("kind", ["station", "teleop"])
def test_a_socket_to_a_station_not_live_closes_with_4409_and_to_none_with_4404(app, world, kind):
    client = TestClient(app)
    protocols = ["rac.v1", f"rac.token.{ADMIN_TOKEN}"]
    for station_id, status in ((world.station(), 409), (MAX_INT32, 404)):
        with client.websocket_connect(f"/ws/{kind}/{station_id}", subprotocols=protocols) as ws:
            frame = ws.receive_json()
            assert frame["type"] == "error" and frame["status"] == status, frame
            with pytest.raises(WebSocketDisconnect) as closed:
                ws.receive_json()
        assert closed.value.code == 4000 + status
