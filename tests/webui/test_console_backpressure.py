"""The camera publisher and a slow page: the newest frame goes out, stale ones are dropped, never queued.

No browser here: the clients are stand-ins with viser's client surface the publisher uses (image
handles, ``flush``, ``local_storage.get_item``), and the page's answer to the delivery round trip is
released by the test, as a busy browser would release it late.
"""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np

from rac_core.errors import NotFound
from rac_core.vocabulary import Role
from server.api.auth import Principal
from tests.waiting import wait_until
from webui.console import CAMERAS, ConsoleConfig, OperatorConsole, _ClientView


class SlowPage:
    """A client whose page answers each round trip only when the test says so."""

    def __init__(self, client_id: int = 1, answers: bool = True) -> None:
        self.client_id = client_id
        self.answers = answers
        self.released = threading.Semaphore(0)
        self.asked = 0
        self.local_storage = self

    def flush(self) -> None:
        pass

    def get_item(self, key: str, timeout: float | None = None) -> str | None:
        self.asked += 1
        if not self.answers:
            time.sleep(timeout or 0.0)
        if not self.answers or not self.released.acquire(timeout=timeout):
            raise TimeoutError("the page did not answer")
        return None


class Shown:
    """An image handle: remembers what it was last set to."""

    def __init__(self) -> None:
        self.image = None


class Station:
    """The part of a StationService the publisher reads: the newest frame."""

    def __init__(self) -> None:
        self.latest = SimpleNamespace(seq=0, observation=None, frame=None)

    def show(self, frame: int) -> None:
        images = {cam: np.full((8, 8, 3), frame, np.uint8) for cam in CAMERAS}
        self.latest = SimpleNamespace(seq=frame, observation=SimpleNamespace(images=images), frame=None)


class Manager:
    def __init__(self, station: Station) -> None:
        self.station = station

    def get(self, station_id: int) -> Station:
        if station_id != 1:
            raise NotFound("no such station")
        return self.station


def make_console(frames_in_flight: int, page: SlowPage, ack_timeout_s: float = 5.0):
    station = Station()
    settings = SimpleNamespace(host="127.0.0.1", viser_port=0)
    console = OperatorConsole(Manager(station), None, None, settings,
                              config=ConsoleConfig(camera_view_hz=1000.0, frames_in_flight=frames_in_flight,
                                                   ack_timeout_s=ack_timeout_s))
    view = _ClientView(client=page, principal=Principal(None, "op", Role.OPERATOR), station_id=1,
                       images={cam: Shown() for cam in CAMERAS})
    view.status_at = float("inf")  # no status panel here: the stand-in has none
    console._views[page.client_id] = view
    return console, station, view


def shown_frame(view: _ClientView) -> int:
    return int(view.images["overhead"].image[0, 0, 0])


def test_a_slow_page_gets_the_newest_frame_once_it_caught_up_not_the_ones_in_between():
    page = SlowPage()
    console, station, view = make_console(1, page)
    try:
        last: dict = {}
        station.show(1)
        assert console.publish_cameras(last) == len(CAMERAS)
        assert shown_frame(view) == 1 and view.in_flight == 1
        for frame in (2, 3, 4):  # the page is still busy with frame 1
            time.sleep(0.002)
            station.show(frame)
            assert console.publish_cameras(last) == 0
        assert shown_frame(view) == 1
        assert view.frames_dropped == 3  # each frame left out counted once
        page.released.release()  # the page took frame 1 in
        wait_until(lambda: view.in_flight == 0)
        assert console.publish_cameras(last) == len(CAMERAS)
        assert shown_frame(view) == 4  # the newest, frames 2 and 3 never go out
        assert view.images_sent == 2
    finally:
        page.answers = False
        console.stop()


def test_without_backpressure_every_frame_goes_out_and_no_round_trip_is_asked():
    page = SlowPage()
    console, station, view = make_console(0, page)
    last: dict = {}
    for frame in (1, 2, 3):
        station.show(frame)
        assert console.publish_cameras(last) == len(CAMERAS)
        time.sleep(0.002)
    assert shown_frame(view) == 3 and view.frames_dropped == 0 and page.asked == 0
    console.stop()


def test_a_page_that_never_answers_still_gets_frames_one_per_timeout():
    page = SlowPage(answers=False)
    console, station, view = make_console(1, page, ack_timeout_s=0.05)
    try:
        last: dict = {}
        station.show(1)
        console.publish_cameras(last)
        wait_until(lambda: view.in_flight == 0)
        assert view.acks_lost == 1
        station.show(2)
        assert console.publish_cameras(last) == len(CAMERAS)
        assert shown_frame(view) == 2
    finally:
        console.stop()


def test_more_frames_in_flight_pipeline_before_dropping():
    frames_in_flight = 2
    page = SlowPage()
    console, station, view = make_console(frames_in_flight, page)
    try:
        last: dict = {}
        sent = []
        for frame in (1, 2, 3):
            station.show(frame)
            sent.append(console.publish_cameras(last) > 0)
            time.sleep(0.002)
        assert sent == [True, True, False] and view.frames_dropped == 1
    finally:
        for _ in range(frames_in_flight):
            page.released.release()
        console.stop()


def test_each_client_gets_its_own_stations_frames_even_when_the_frame_numbers_agree():
    # each station numbers its own frames: two stations at the same number are two different frames
    one, two = Station(), Station()
    one.show(1)
    two.show(1)
    two.latest.observation.images = {cam: np.full((8, 8, 3), 200, np.uint8) for cam in CAMERAS}
    stations = {1: one, 2: two}
    manager = SimpleNamespace(get=lambda station_id: stations[station_id])
    console = OperatorConsole(manager, None, None, SimpleNamespace(host="127.0.0.1", viser_port=0),
                              config=ConsoleConfig(camera_view_hz=1000.0))
    views = {}
    for client_id, station_id in ((1, 1), (2, 2)):
        views[client_id] = _ClientView(client=SlowPage(client_id), principal=Principal(None, "op", Role.OPERATOR),
                                       station_id=station_id, images={cam: Shown() for cam in CAMERAS})
        console._views[client_id] = views[client_id]
    last: dict = {}
    assert console.publish_cameras(last) == 2 * len(CAMERAS)
    assert shown_frame(views[1]) == 1 and shown_frame(views[2]) == 200

    views[1].station_id = 2  # client 1 switches to station 2, whose frame has the same number
    assert console.publish_cameras(last) == len(CAMERAS)
    assert shown_frame(views[1]) == 200
