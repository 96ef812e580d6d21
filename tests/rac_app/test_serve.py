"""The composition root: ``rac serve``'s app runs the console beside the stations, in order."""

from __future__ import annotations

from contextlib import contextmanager

from fastapi.testclient import TestClient

from rac_app import serve
from server.app import create_app
from tests.server.conftest import make_settings


def test_services_run_while_the_app_serves_and_stop_before_the_stations(tmp_path, sqlite_url):
    events = []

    @contextmanager
    def service(app):
        events.append(("start", app.state.stations.ids()))
        try:
            yield
        finally:
            events.append(("stop", app.state.stations.ids()))

    app = create_app(make_settings(tmp_path / "data", sqlite_url), services=(service,))
    with TestClient(app) as client:
        assert events == [("start", [])]
        assert client.get("/api/v1/health").status_code == 200
    assert events == [("start", []), ("stop", [])]


def test_without_the_sim_station_rac_serve_starts_no_console(tmp_path, sqlite_url, monkeypatch):
    started = []
    monkeypatch.setattr(serve, "start_console", lambda *args: started.append(args))
    settings = make_settings(tmp_path / "data", sqlite_url).model_copy(update={"sim_station": False})
    with TestClient(serve.create_app(settings)) as client:
        assert client.get("/vr").status_code == 200
    assert started == []
