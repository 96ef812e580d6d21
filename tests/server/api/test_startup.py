"""``app.state.startup``: the step an app's start-up is busy with, for ``rac serve``'s notice."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.api.startup import StartupProgress
from tests.server.conftest import make_settings


def test_the_innermost_step_is_the_one_running_and_a_raising_step_is_the_failed_one():
    progress = StartupProgress()
    assert progress.running() is None
    with progress.step("the simulated station sim-1"):
        assert progress.running() == "the simulated station sim-1"
        with progress.step("its render process"):
            assert progress.running() == "its render process"
        assert progress.running() == "the simulated station sim-1"
    assert progress.running() is None and progress.failed() is None
    with pytest.raises(RuntimeError), progress.step("the operator console"):
        raise RuntimeError("no GL context")
    assert progress.failed() == "the operator console" and progress.running() is None


def test_the_lifespan_names_the_simulated_station_while_it_starts(tmp_path, sqlite_url, monkeypatch):
    import server.station.bootstrap as bootstrap

    app = create_app(make_settings(tmp_path / "data", sqlite_url), start_stations=True)
    seen = []
    monkeypatch.setattr(bootstrap, "start_sim_station", lambda *args, **kw: seen.append(app.state.startup.running()))
    with TestClient(app):
        assert seen == ["the simulated station sim-1"]
        assert app.state.startup.running() is None
