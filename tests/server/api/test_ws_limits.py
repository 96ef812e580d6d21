"""Watching a station is capped and shared; a teleop socket is held to its rate.

``/ws/station`` sockets: at most ``observers_per_user`` per user and ``observers_per_station``
per station (past either: an error frame and close 4429 naming the setting), and all of a
station's sockets read one feed built once a period, however many read it. ``/ws/teleop``:
past ``teleop_max_hz`` a message is answered with a ``rate`` error, unread, and counted.
"""

from __future__ import annotations

import json
import time

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from rac_core.scripted_policies import WeakExpertPolicy
from rac_core.sim.env import SimBackend, SimConfig
from rac_core.vocabulary import EpisodeMode, Protocol, Role
from server.api import sockets
from server.api.app import create_app
from server.api.auth import hash_token, new_token
from server.api.sockets import StateFeed
from server.station.service import StationService
from storage.repositories import budget, experiments, stations, tasks, users
from tests.server.conftest import make_settings
from tests.waiting import wait_until

pytestmark = pytest.mark.slow

PER_USER, PER_STATION = 2, 3
TELEOP_HZ = 2.0  # low, so that how fast this machine answers a flood cannot refill the bucket in time


def _user(db, name: str, role: Role) -> tuple[int, str]:
    token = new_token()
    with db.session() as s:
        user = users.create_user(s, name=name, role=role)
        users.create_token(s, user.id, token_hash=hash_token(token))
        return user.id, token


@pytest.fixture
def live(tmp_path, sqlite_url):
    settings = make_settings(tmp_path, sqlite_url).model_copy(
        update={"observers_per_user": PER_USER, "observers_per_station": PER_STATION, "teleop_max_hz": TELEOP_HZ})
    app = create_app(settings)
    db = app.state.db
    ana_id, ana = _user(db, "ana", Role.OPERATOR)
    _, bob = _user(db, "bob", Role.OPERATOR)
    _, sue = _user(db, "sue", Role.SUPERVISOR)
    with db.session() as s:
        station = stations.create_station(s, name="sim-limits")
        stations.assign_operator(s, station.id, ana_id)
        station_id = station.id
    backend = SimBackend(SimConfig())
    service = StationService(station_id, db, app.state.frames, backend,
                             policy_for=lambda _exp: WeakExpertPolicy(backend, failure_rate=0.0), max_episode_s=30)
    app.state.stations.add(service)
    with TestClient(app) as client:
        yield {"client": client, "app": app, "station": station_id, "service": service,
               "ana": ana, "bob": bob, "sue": sue}
    service.stop()


def _watch(live, token: str):
    return live["client"].websocket_connect(f"/ws/station/{live['station']}",
                                            subprotocols=["rac.v1", f"rac.token.{token}"])


def _refused(ws) -> tuple[dict, WebSocketDisconnect]:
    frame = ws.receive_json()
    with pytest.raises(WebSocketDisconnect) as closed:
        ws.receive_json()
    return frame, closed.value


def test_observer_sockets_past_the_per_user_cap_are_refused_with_4429(live):
    with _watch(live, live["bob"]) as first, _watch(live, live["bob"]) as second:
        assert first.receive_json()["type"] == "state" and second.receive_json()["type"] == "state"
        with _watch(live, live["bob"]) as third:
            frame, closed = _refused(third)
        assert frame["type"] == "error" and frame["status"] == 429
        assert f"RAC_OBSERVERS_PER_USER={PER_USER}" in frame["message"] and "bob" in frame["message"]
        assert closed.code == 4429 and "RAC_OBSERVERS_PER_USER" in closed.reason
        # another user is counted apart, and the two streams still flow
        with _watch(live, live["ana"]) as anas:
            assert anas.receive_json()["type"] == "state"
        assert first.receive_json()["type"] == "state"
    # a closed socket gives its slot back
    wait_until(lambda: live["app"].state.observers.open(live["station"]) == 0, 10, "the slots given back")
    with _watch(live, live["bob"]) as again:
        assert again.receive_json()["type"] == "state"


def test_a_station_serves_at_most_its_cap_of_observers_whoever_they_are(live):
    with _watch(live, live["bob"]) as b1, _watch(live, live["bob"]) as b2, _watch(live, live["ana"]) as a1:
        for ws in (b1, b2, a1):
            assert ws.receive_json()["type"] == "state"
        with _watch(live, live["sue"]) as late:  # a supervisor too: the cap protects the station
            frame, closed = _refused(late)
        assert frame["status"] == 429 and f"RAC_OBSERVERS_PER_STATION={PER_STATION}" in frame["message"]
        assert closed.code == 4429


def test_all_sockets_of_a_station_read_one_feed_built_once_a_period(live):
    feed = live["app"].state.observers.feed(live["service"])
    with _watch(live, live["bob"]) as b1, _watch(live, live["bob"]) as b2, _watch(live, live["ana"]) as a1:
        before = feed.builds
        frames = [[ws.receive_json() for _ in range(5)] for ws in (b1, b2, a1)]
        built = feed.builds - before
    # 15 frames sent, about 5 built: one per period for the three sockets together
    assert built <= 5 + 2, built
    assert all(f["type"] == "state" and f["station_id"] == live["station"] for got in frames for f in got)


def test_the_feed_rebuilds_every_period_but_reads_the_budget_once_per_its_age(live, monkeypatch):
    """A rebuild used to query the round's budget each time, ten times a second: nearly all the CPU
    that watching a station took from the control loop's core. It now reuses a read younger than
    ``FEED_BUDGET_MAX_AGE_S``; the frames are the same."""
    service = live["service"]
    with live["app"].state.db.session() as s:
        task = tasks.create_task(s, name="feed-task", subtasks=["insert"])
        exp = experiments.create_experiment(s, name="feed-exp", task_id=task.id, protocol=Protocol.RAC,
                                            round_budget=1_000, num_rounds=2)
        budget.close_round(s, budget.open_round(s, exp.id).id)
        round_id = budget.open_round(s, exp.id).id
    service.start_episode(round_id, mode=EpisodeMode.INTERVENTION, operator_id=None)
    now = [0.0]
    feed = StateFeed(service, hz=10.0, clock=lambda: now[0])

    def frames(n: int) -> list[dict]:
        got = []
        for _ in range(n):
            got.append(json.loads(feed.latest()[1]))
            now[0] += 2 * feed.period_s  # past a period (exactly one may round to under it): each call rebuilds
        return got

    monkeypatch.setattr(sockets, "FEED_BUDGET_MAX_AGE_S", 3600.0)  # no read ages here, however slow the machine
    reads = service.budget_reads
    cached = frames(20)
    assert feed.builds == 20 and service.budget_reads - reads == 1
    monkeypatch.setattr(sockets, "FEED_BUDGET_MAX_AGE_S", 0.0)  # as before: a query per rebuild
    fresh = frames(5)
    assert feed.builds == 25 and service.budget_reads - reads == 6
    assert all(f["type"] == "state" and f["budget"] == fresh[0]["budget"] for f in cached + fresh)
    assert fresh[0]["budget"]["budget"] == 1_000 and fresh[0]["budget"]["recording_episodes"] == 1


def _message(seq: int) -> str:
    pose = {"position": [0.1, 1.0, -0.3], "quaternion": [0.0, 0.0, 0.0, 1.0]}
    return json.dumps({"seq": seq, "t_client": 1.0, "right": {"pose": pose, "buttons": {"grip": False, "trigger": 0.0}}})


def test_teleop_messages_past_the_rate_get_a_rate_error_and_change_nothing(live):
    accepted_before = live["service"].teleop.accepted
    with live["client"].websocket_connect(f"/ws/teleop/{live['station']}",
                                          subprotocols=["rac.v1", f"rac.token.{live['ana']}"]) as ws:
        n = 100
        started = time.monotonic()
        for seq in range(1, n + 1):  # a flood: all sent before any answer is read
            ws.send_text(_message(seq))
        answers = [ws.receive_json() for _ in range(n)]
        elapsed = time.monotonic() - started
        acks = [a for a in answers if a["type"] == "ack"]
        refused = [a for a in answers if a["type"] == "error"]
        assert len(acks) + len(refused) == n  # every message is answered
        assert 1 <= len(acks) <= 1 + TELEOP_HZ * elapsed, (len(acks), elapsed)
        assert all(r["limit"] == "rate" and r["status"] == 429 for r in refused), refused[:2]
        assert refused[-1]["dropped"] == len(refused) and "more than 2 messages per second" in refused[-1]["message"]
        # the refused ones were not read: the device took exactly the acked ones
        assert live["service"].teleop.accepted - accepted_before == len(acks)
        # once the bucket refilled, the socket takes a message again
        seq = n + 1
        deadline = time.monotonic() + 20
        while True:
            ws.send_text(_message(seq))
            seq += 1
            if ws.receive_json()["type"] == "ack":
                break
            assert time.monotonic() < deadline, "the rate never let a message through again"
            time.sleep(0.1)


def test_a_headset_stream_passes_the_default_rate_and_a_flood_is_held_to_it():
    from server.settings import Settings
    from server.api.sockets import MessageRate

    hz = Settings(admin_token="x" * 16).teleop_max_hz
    assert hz == 120.0
    now = [0.0]
    headset = MessageRate(hz, clock=lambda: now[0])
    passed = 0
    for k in range(int(90 * 10)):  # a 90 Hz headset for 10 s, with 5 ms of jitter
        now[0] = k / 90 + (0.005 if k % 2 else 0.0)
        passed += headset.take()
    assert passed == 900 and headset.dropped == 0
    now[0] = 0.0
    flood = MessageRate(hz, clock=lambda: now[0])
    passed = 0
    for k in range(10_000):  # 1000 messages a second for 10 s
        now[0] = k / 1000
        passed += flood.take()
    assert passed <= hz * 10 + hz * 0.25 + 1 and flood.dropped >= 10_000 - passed
