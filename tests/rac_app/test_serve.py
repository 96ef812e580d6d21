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
    """The last lines `rac serve` prints: the console, /supervisor, /vr, the API and the token to use.

    On a machine too loaded to start within ``STARTUP_NOTICE_S`` of its "RaC API on" line, it says
    so by then, naming what it is still starting, and prints the banner again once it serves.
    """
    import os
    import socket
    import subprocess
    import sys
    import time

    from rac_app.cli import STARTUP_NOTICE_S
    from tests.waiting import wait_until

    def free_port() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    port, viser = free_port(), free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("RAC_DATABASE_URL", "RAC_ADMIN_TOKEN")}
    env.update(RAC_DATA_DIR=str(tmp_path / "data"), RAC_PORT=str(port), RAC_VISER_PORT=str(viser),
               RAC_CAMERA_WIDTH="32", RAC_CAMERA_HEIGHT="32", MUJOCO_GL=env.get("MUJOCO_GL", "egl"))
    where = [
        f"  operator console  http://127.0.0.1:{viser}",
        f"  supervisor page   http://127.0.0.1:{port}/supervisor",
        f"  VR headset page   http://127.0.0.1:{port}/vr",
        f"  REST API          http://127.0.0.1:{port}/api/v1 (docs: http://127.0.0.1:{port}/docs)",
        "  sign in with      rac-dev-admin-token (the development admin token); an operator's own: "
        "rac token create NAME",
    ]
    log = tmp_path / "serve.log"
    with log.open("w") as out:
        proc = subprocess.Popen([sys.executable, "-c", "from rac_app.cli import app; app()", "serve"], env=env,
                                stdout=out, stderr=subprocess.STDOUT)

    def said(*marks: str) -> bool:  # or it exited, which the asserts below report with its output
        text = log.read_text()
        return any(mark in text for mark in marks) or proc.poll() is not None

    def serving() -> bool:
        text = log.read_text()
        served = "RaC is serving:" in text and where[-1] in text[text.index("RaC is serving:"):]
        return served or proc.poll() is not None

    # the test's 600 s, less the shutdown below: how long start-up may take on a loaded machine
    deadline = time.monotonic() + 480
    try:
        # imports and the migration come before the API line: slow when loaded, and promised nothing
        wait_until(lambda: said("RaC API on"), deadline - time.monotonic(),
                   lambda: f"no API line:\n{log.read_text()}", 0.5)
        # from there, what rac serve promises: served, or saying what it still starts, within STARTUP_NOTICE_S
        wait_until(lambda: said("RaC is serving:", "RaC is still starting"), STARTUP_NOTICE_S + 45,
                   lambda: f"silent {STARTUP_NOTICE_S:g} s after its API line:\n{log.read_text()}", 0.5)
        wait_until(serving, deadline - time.monotonic(), lambda: f"never served:\n{log.read_text()}", 0.5)
        text = log.read_text()
        assert proc.poll() is None, text
        tail = text[text.index("RaC is serving:"):].splitlines()
        assert tail[1:6] == where, text
        assert "Application startup complete" in text[:text.index("RaC is serving:")]  # printed after start-up
        if "RaC is still starting" in text:  # a loaded machine: the notice came first, with the same addresses
            notice = text[text.index("RaC is still starting"):].splitlines()
            assert notice[0] in [f"RaC is still starting {step}; then it serves:" for step in
                                 ("the simulated station sim-1", "the operator console", "the API")], text
            assert notice[1:6] == where, text
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:  # stuck in start-up or shutdown: the assert above says which
            proc.kill()
            proc.wait()


def test_a_start_up_still_under_way_is_announced_naming_its_step():
    """Past the notice time the banner comes early, headed by the step still starting, then a line
    per step, and the banner again once uvicorn serves."""
    import threading

    from rac_app.cli import announce_when_serving
    from rac_app.serve import startup_banner
    from server.api.startup import StartupProgress
    from server.settings import Settings
    from tests.waiting import wait_until

    settings = Settings(port=9000, viser_port=9001)
    server = type("Server", (), {"started": False, "should_exit": False})()
    startup, said = StartupProgress(), []
    station = startup.step("the simulated station sim-1")
    station.__enter__()
    banner = threading.Thread(target=announce_when_serving, args=(server, settings, True, startup),
                              kwargs={"notice_after_s": 0.0, "poll_s": 0.01, "say": said.append})
    banner.start()
    try:
        wait_until(lambda: said, 10, "no notice")
        assert said == ["\n".join(startup_banner(settings, console=True, starting="the simulated station sim-1"))]
        assert said[0].startswith("RaC is still starting the simulated station sim-1; then it serves:\n"
                                  "  operator console")
        station.__exit__(None, None, None)
        with startup.step("the operator console"):
            wait_until(lambda: len(said) == 2, 10, lambda: f"no line for the console; said {said}")
        assert said[1] == "RaC is still starting the operator console"
        server.started = True
        banner.join(10)
    finally:
        server.should_exit = True
        banner.join(10)
    assert said[2:] == ["\n".join(startup_banner(settings, console=True))]


def test_before_the_notice_time_only_the_banner_is_printed():
    """A start-up over within the notice time prints the banner alone, once uvicorn serves."""
    from rac_app.cli import announce_when_serving
    from rac_app.serve import startup_banner
    from server.api.startup import StartupProgress
    from server.settings import Settings

    settings = Settings(port=9000, viser_port=9001)
    server = type("Server", (), {"started": True, "should_exit": False})()
    said = []
    announce_when_serving(server, settings, False, StartupProgress(), notice_after_s=3600, say=said.append)
    assert said == ["\n".join(startup_banner(settings, console=False))]


def test_a_failed_start_up_or_a_stop_during_it_prints_no_banner():
    """A step that raised ends the announcing silently (start-up says why); a SIGTERM or Ctrl-C during
    start-up, which uvicorn acts on only once start-up is over, is answered at once."""
    import pytest

    from rac_app.cli import announce_when_serving
    from server.api.startup import StartupProgress
    from server.settings import Settings

    settings = Settings(port=9000, viser_port=9001)
    server = type("Server", (), {"started": False, "should_exit": False})()
    failed, said = StartupProgress(), []
    with pytest.raises(RuntimeError), failed.step("the operator console"):
        raise RuntimeError("no GL context")
    announce_when_serving(server, settings, True, failed, notice_after_s=0.0, say=said.append)
    assert said == []

    server.should_exit = True
    stopping = StartupProgress()
    with stopping.step("the operator console"):
        announce_when_serving(server, settings, True, stopping, notice_after_s=3600, say=said.append)
    assert said == ["rac serve stops once start-up is over (now starting the operator console)"]


def test_the_console_service_names_its_step_while_the_console_starts(tmp_path, sqlite_url, monkeypatch):
    seen = []

    def start_console(settings, db, store, manager, **_kw):
        seen.append(app.state.startup.running())
        return type("Stopped", (), {"stop": lambda self: None})()

    monkeypatch.setattr(serve, "start_console", start_console)
    app = create_app(make_settings(tmp_path / "data", sqlite_url), services=(serve.console_service,))
    with TestClient(app):
        assert seen == ["the operator console"]
        assert app.state.startup.running() is None  # start-up is over


def test_a_secret_admin_token_is_named_not_printed():
    from rac_app.serve import startup_banner
    from server.settings import Settings

    secret = "a-real-secret-token-of-the-lab"
    lines = startup_banner(Settings(admin_token=secret, port=9000, viser_port=9001), console=False)
    assert not any(secret in line for line in lines)
    assert "  sign in with      the RAC_ADMIN_TOKEN you set (admin); an operator's own: rac token create NAME" in lines
    assert not any("operator console" in line for line in lines)  # no console without a station
