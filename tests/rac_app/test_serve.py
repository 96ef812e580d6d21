"""The composition root: ``rac serve``'s app runs the console beside the stations, in order."""

from __future__ import annotations

from contextlib import contextmanager

from fastapi.testclient import TestClient

from rac_app import serve
from server.api.app import create_app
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


def test_rac_serve_ends_its_start_up_saying_where_everything_is(tmp_path):
    """The last lines `rac serve` prints: the console, /supervisor, /vr, the API and the token to use."""
    import os
    import socket
    import subprocess
    import sys

    from tests.waiting import wait_until

    def free_port() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    port, viser = free_port(), free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("RAC_DATABASE_URL", "RAC_ADMIN_TOKEN")}
    env.update(RAC_DATA_DIR=str(tmp_path / "data"), RAC_PORT=str(port), RAC_VISER_PORT=str(viser),
               RAC_CAMERA_WIDTH="32", RAC_CAMERA_HEIGHT="32", MUJOCO_GL=env.get("MUJOCO_GL", "egl"))
    log = tmp_path / "serve.log"
    with log.open("w") as out:
        proc = subprocess.Popen([sys.executable, "-c", "from rac_app.cli import app; app()", "serve"], env=env,
                                stdout=out, stderr=subprocess.STDOUT)
    try:
        wait_until(lambda: "sign in with" in log.read_text() or proc.poll() is not None, 180,
                   "rac serve printed no start-up banner", 0.5)
        text = log.read_text()
        assert proc.poll() is None, text
        tail = text[text.index("RaC is serving:"):].splitlines()
        assert tail[1:6] == [
            f"  operator console  http://127.0.0.1:{viser}",
            f"  supervisor page   http://127.0.0.1:{port}/supervisor",
            f"  VR headset page   http://127.0.0.1:{port}/vr",
            f"  REST API          http://127.0.0.1:{port}/api/v1 (docs: http://127.0.0.1:{port}/docs)",
            "  sign in with      rac-dev-admin-token (the development admin token); an operator's own: "
            "rac token create NAME",
        ], text
        assert "Application startup complete" in text[:text.index("RaC is serving:")]  # printed after start-up
    finally:
        proc.terminate()
        proc.wait(timeout=60)


def test_a_secret_admin_token_is_named_not_printed():
    from rac_app.serve import startup_banner
    from server.settings import Settings

    secret = "a-real-secret-token-of-the-lab"
    lines = startup_banner(Settings(admin_token=secret, port=9000, viser_port=9001), console=False)
    assert not any(secret in line for line in lines)
    assert "  sign in with      the RAC_ADMIN_TOKEN you set (admin); an operator's own: rac token create NAME" in lines
    assert not any("operator console" in line for line in lines)  # no console without a station
