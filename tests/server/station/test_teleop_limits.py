"""/ws/teleop on a live station: a pose outside the controller workspace, a non-finite one and an
int64-overflowing sequence number each get an error frame naming the limit and the clutch state it
left; the clutch an operator holds does not drop, and the connection goes on."""

from __future__ import annotations

import json
import queue
import threading
import time

import pytest
from fastapi.testclient import TestClient

from rac_core.scripted_policies import WeakExpertPolicy
from rac_core.sim.env import SimBackend, SimConfig
from rac_core.vocabulary import Protocol, Role
from server.api.app import create_app
from server.api.auth import hash_token, new_token
from server.station.service import StationService
from storage.repositories import budget, experiments, stations, tasks, users
from tests.server.conftest import make_settings
from tests.waiting import wait_for

pytestmark = pytest.mark.slow
STARVED_STREAM_S = 5.0  # the stale-input guard's limit here (s): longer than a loaded machine starves a thread


@pytest.fixture
def live(tmp_path, sqlite_url):
    """A simulated station with a collecting intervention round, and its operator's token."""
    app = create_app(make_settings(tmp_path, sqlite_url))
    db = app.state.db
    token = new_token()
    with db.session() as s:
        op = users.create_user(s, name="ana", role=Role.OPERATOR)
        users.create_token(s, op.id, token_hash=hash_token(token))
        station = stations.create_station(s, name="sim-limits")
        stations.assign_operator(s, station.id, op.id)
        task = tasks.create_task(s, name="bimanual-assembly", subtasks=["insert", "seat", "place"])
        exp = experiments.create_experiment(s, name="limits", task_id=task.id, protocol=Protocol.RAC,
                                            round_budget=100_000, num_rounds=2)
        budget.close_round(s, budget.open_round(s, exp.id).id)
        station_id, round_id = station.id, budget.open_round(s, exp.id).id
    backend = SimBackend(SimConfig())
    service = StationService(station_id, db, app.state.frames, backend,
                             policy_for=lambda _exp: WeakExpertPolicy(backend, failure_rate=0.0), max_episode_s=60)
    # The operator below streams from a thread of this process, beside the station, the API and the
    # test client: a loaded machine can starve it past the 100 ms stale-input guard, which then
    # drops the clutch this test watches. Its limit here is one no scheduler stall reaches; the
    # guard's own tests are in tests/rac_core/test_teleop.py and tests/server/station/test_station_live.py.
    service.human.guard.timeout_s = STARVED_STREAM_S
    app.state.stations.add(service)
    with TestClient(app) as client:
        yield {"client": client, "station": station_id, "round": round_id, "token": token}
    service.stop()


def _state(live) -> dict:
    r = live["client"].get(f"/api/v1/stations/{live['station']}/state",
                           headers={"Authorization": f"Bearer {live['token']}"})
    assert r.status_code == 200, r.text
    return r.json()


def _wait(live, predicate, timeout: float = 20.0) -> dict:
    return wait_for(lambda: _state(live), predicate, timeout, "station never reached the expected state")


def _message(seq: int, *, grip: bool, position=(0.0, 0.0, 0.0)) -> str:
    pose = {"position": list(position), "quaternion": [0.0, 0.0, 0.0, 1.0]}
    return json.dumps({"seq": seq, "t_client": 1.0, "right": {"pose": pose, "buttons": {"grip": grip, "trigger": 0.0}}})


class Operator(threading.Thread):
    """Holds the grip, streaming at 72 Hz like a headset; :meth:`send` slips one extra message in and
    returns the station's answer to it."""

    def __init__(self, ws, seq: int = 1) -> None:
        super().__init__(daemon=True)
        self.ws, self.seq, self.acks = ws, seq, 0
        self._done = threading.Event()
        self._extra: queue.Queue = queue.Queue()
        self._answers: queue.Queue = queue.Queue()

    def run(self) -> None:
        while not self._done.is_set():
            try:
                self.ws.send_text(self._extra.get_nowait())
                self._answers.put(self.ws.receive_json())
            except queue.Empty:
                pass
            self.ws.send_text(_message(self.seq, grip=True))
            answer = self.ws.receive_json()
            assert answer["type"] == "ack", answer
            self.acks += 1
            self.seq += 1
            time.sleep(1 / 72)

    def send(self, raw: str) -> dict:
        self._extra.put(raw)
        return self._answers.get(timeout=10)

    def stop(self) -> None:
        self._done.set()
        self.join(5)


def test_hostile_poses_and_sequence_numbers_are_refused_and_the_held_clutch_stays(live):
    c, sid = live["client"], live["station"]
    r = c.post(f"/api/v1/stations/{sid}/episodes", json={"round_id": live["round"], "mode": "intervention", "seed": 1},
               headers={"Authorization": f"Bearer {live['token']}"})
    assert r.status_code == 201, r.text
    _wait(live, lambda s: s["snapshot"]["running"])
    with c.websocket_connect(f"/ws/teleop/{sid}?token={live['token']}") as ws:
        operator = Operator(ws)
        operator.start()
        try:
            engaged = _wait(live, lambda s: s["snapshot"]["clutch"] and s["snapshot"]["phase"] == "recovery")
            trips = engaged["teleop"]["stale_trips"]

            far = operator.send(_message(operator.seq + 1000, grip=True, position=(1e300, 0.0, 0.0)))
            assert far["type"] == "error" and far["limit"] == "workspace", far
            assert far["field"] == "right.pose.position" and "outside the controller workspace" in far["message"]
            assert far["clutch"] == "engaged" and far["phase"] == "recovery"
            assert "clutch stays engaged" in far["message"] and far["last_seq"] < operator.seq + 1000

            nan = operator.send(_message(operator.seq + 1000, grip=True).replace("[0.0, 0.0, 0.0]", "[NaN, 0.0, 0.0]", 1))
            assert nan["limit"] == "finite" and nan["clutch"] == "engaged", nan

            huge = operator.send(_message(2**70, grip=True))
            assert huge["limit"] == "seq_range" and huge["field"] == "seq", huge
            assert "less than or equal to 9223372036854775807" in huge["message"]

            back = operator.send(_message(0, grip=True))
            assert back["limit"] == "seq_order" and "new connection" in back["message"], back

            acks = operator.acks
            state = _wait(live, lambda s: operator.acks >= acks + 10)  # normal numbers are still accepted
            assert state["snapshot"]["clutch"] and state["snapshot"]["phase"] == "recovery"
            assert state["teleop"]["stale_trips"] == trips  # the refusals never dropped the clutch
        finally:
            operator.stop()
    with c.websocket_connect(f"/ws/teleop/{sid}?token={live['token']}") as ws:
        ws.send_text(_message(0, grip=False, position=(0.0, 0.0, 11.0)))  # a new connection starts at 0
        frame = ws.receive_json()
        assert frame["limit"] == "workspace" and frame["last_seq"] is None, frame
        ws.send_text(_message(0, grip=False))
        assert ws.receive_json()["type"] == "ack"
        _wait(live, lambda s: not s["snapshot"]["clutch"])
        ws.send_text(_message(1, grip=False, position=(0.0, 0.0, 11.0)))
        frame = ws.receive_json()
        assert frame["clutch"] == "released" and "clutch stays released" in frame["message"], frame
