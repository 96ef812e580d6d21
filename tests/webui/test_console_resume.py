"""The console's Resume robot button and the held robot in the status panel (xArm station on the stand-in)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from rac_core.robot.config import parse_robot_config
from rac_core.robot.xarm import xarm_backend
from rac_core.vocabulary import Role
from server.api.auth import Principal
from server.station.service import StationManager, StationService
from storage.framestore import FrameStore
from storage.repositories import stations
from tests.rac_core.robot.test_xarm_backend import CONFIG
from webui.console import ConsoleConfig, OperatorConsole, _ClientView, status_html


class _Browser:
    """What the button's handler touches of a browser: its id and the notifications it shows."""

    def __init__(self) -> None:
        self.client_id = 1
        self.notes: list[tuple[str, str]] = []

    def add_notification(self, title: str, body: str, **_kw) -> None:
        self.notes.append((title, body))


@pytest.fixture
def console(sqlite_db, tmp_path):
    with sqlite_db.session() as s:
        station_id = stations.create_station(s, name="xarm-1", backend="robot").id
    backend = xarm_backend(parse_robot_config(CONFIG), stand_in=True, noise=0.0)
    manager = StationManager()
    manager.add(StationService(station_id, sqlite_db, FrameStore(tmp_path / "frames"), backend))
    console = OperatorConsole(manager, sqlite_db, None, SimpleNamespace(host="127.0.0.1", viser_port=0),
                              config=ConsoleConfig())
    view = _ClientView(client=_Browser(), principal=Principal(None, "ana", Role.OPERATOR), station_id=station_id)
    yield console, view, backend
    manager.stop_all()


def test_the_status_says_the_robot_is_held_and_what_to_press(console):
    console, view, _ = console
    snap = console.manager.get(view.station_id).loop.snapshot()
    text = status_html(snap, None)
    assert 'id="rac-held"' in text and "press Resume" in text and "Resume robot" in text


def test_resume_robot_lets_the_arms_move_and_a_pressed_emergency_stop_keeps_them_held(console):
    console, view, backend = console
    console.resume_robot(view)
    assert view.client.notes[-1][0] == "Robot resumed"
    assert backend.hold_reason() is None
    assert 'id="rac-held"' not in status_html(console.manager.get(view.station_id).loop.snapshot(), None)
    backend.apis["right"].inject_emergency_stop()
    console.resume_robot(view)
    title, body = view.client.notes[-1]
    assert title == "Still held" and "right arm: emergency_stop 2" in body
    assert "emergency_stop 2" in status_html(console.manager.get(view.station_id).loop.snapshot(), None)
