"""A live station behind the API: start episodes, mark, end interventions; the teleop and state websockets."""

from __future__ import annotations

import json
import threading
import time

import pytest
from fastapi.testclient import TestClient

from rac_core.scripted_policies import WeakExpertPolicy
from rac_core.sim.env import SimBackend, SimConfig
from rac_core.vocabulary import EpisodeMode, EpisodeStatus, LabeledBy, Protocol, Role
from server.api.app import create_app
from server.api.auth import hash_token, new_token
from server.station.service import StationService
from storage.db import Database
from storage.models import Episode, Segment
from storage.repositories import budget, experiments, stations, tasks, users
from tests.server.conftest import ADMIN_TOKEN, make_settings
from tests.waiting import wait_for, wait_until

pytestmark = pytest.mark.slow


def _token(db: Database, name: str, role: Role) -> tuple[int, str]:
    token = new_token()
    with db.session() as s:
        user = users.create_user(s, name=name, role=role)
        users.create_token(s, user.id, token_hash=hash_token(token))
        return user.id, token


@pytest.fixture
def live(tmp_path, sqlite_url):
    settings = make_settings(tmp_path, sqlite_url)
    app = create_app(settings)
    db = app.state.db
    op_id, op_token = _token(db, "ana", Role.OPERATOR)
    _, other_token = _token(db, "bob", Role.OPERATOR)
    with db.session() as s:
        station = stations.create_station(s, name="sim-test")
        stations.assign_operator(s, station.id, op_id)
        task = tasks.create_task(s, name="bimanual-assembly", subtasks=["insert", "seat", "place"])
        exp = experiments.create_experiment(s, name="live", task_id=task.id, protocol=Protocol.RAC,
                                            round_budget=100_000, num_rounds=2)
        r0 = budget.open_round(s, exp.id)
        budget.close_round(s, r0.id)
        r1 = budget.open_round(s, exp.id)
        station_id, round_id = station.id, r1.id
    backend = SimBackend(SimConfig())
    service = StationService(station_id, db, app.state.frames, backend,
                             policy_for=lambda _exp: WeakExpertPolicy(backend, failure_rate=0.0), max_episode_s=30)
    app.state.stations.add(service)
    with TestClient(app) as client:
        yield {"client": client, "station": station_id, "round": round_id, "op": op_token, "other": other_token,
               "db": db, "service": service}
    service.stop()


def _auth(token):
    return {"Authorization": f"Bearer {token}"}


def _state(live):
    r = live["client"].get(f"/api/v1/stations/{live['station']}/state", headers=_auth(live["op"]))
    assert r.status_code == 200, r.text
    return r.json()


def _wait(live, predicate, timeout=10.0):
    return wait_for(lambda: _state(live), predicate, timeout, "station never reached the expected state")


def _controller(seq, *, grip, x=0.0, a=False, b=False, trigger=0.0):
    pose = {"position": [x, 0.0, 0.0], "quaternion": [0.0, 0.0, 0.0, 1.0]}
    buttons = {"grip": grip, "trigger": trigger, "a_x": a, "b_y": b}
    return json.dumps({"seq": seq, "t_client": seq / 72.0, "right": {"pose": pose, "buttons": buttons}})


class _Streamer(threading.Thread):
    """Sends grip-held controller messages at 72 Hz until stopped."""

    def __init__(self, ws, seq, x=0.0):
        super().__init__(daemon=True)
        self.ws, self.seq, self.x, self._stop_flag = ws, seq, x, threading.Event()

    def run(self):
        while not self._stop_flag.is_set():
            self.ws.send_text(_controller(self.seq, grip=True, x=self.x))
            self.ws.receive_json()
            self.seq += 1
            time.sleep(1 / 72)

    def stop(self):
        self._stop_flag.set()
        self.join(5)


def test_operator_drives_an_intervention_over_rest_and_teleop(live):
    c, sid = live["client"], live["station"]
    r = c.post(f"/api/v1/stations/{sid}/episodes", json={"round_id": live["round"], "mode": "intervention", "seed": 3},
               headers=_auth(live["op"]))
    assert r.status_code == 201, r.text
    episode_id = r.json()["episode_id"]
    _wait(live, lambda s: s["snapshot"]["running"] and s["snapshot"]["frame"] > 5)
    # a second start while running is a conflict; marking without an intervention is refused with the reason
    again = c.post(f"/api/v1/stations/{sid}/episodes", json={"round_id": live["round"]}, headers=_auth(live["op"]))
    assert again.status_code == 409
    refused = c.post(f"/api/v1/stations/{sid}/mark", headers=_auth(live["op"]))
    assert refused.status_code == 409 and "engage the clutch" in refused.json()["message"]

    with c.websocket_connect(f"/ws/teleop/{sid}?token={live['op']}") as ws:
        seq = 1
        ws.send_text(_controller(seq, grip=False))
        assert ws.receive_json()["type"] == "ack"
        # malformed and non-finite messages: an error frame each, nothing changes
        accepted_before = _state(live)["teleop"]["accepted"]
        ws.send_text("{not json")
        assert ws.receive_json()["type"] == "error"
        ws.send_text(_controller(seq + 1, grip=True).replace("0.0, 0.0, 0.0, 1.0", "NaN, 0.0, 0.0, 1.0"))
        assert ws.receive_json()["type"] == "error"
        assert _state(live)["teleop"]["accepted"] == accepted_before
        assert _state(live)["snapshot"]["phase"] == "policy"
        # grip held: the human takes over, in recovery (rule 1)
        for k in range(20):
            seq += 1
            ws.send_text(_controller(seq, grip=True, x=0.002 * k))
            ws.receive_json()
            time.sleep(1 / 72)
        # the grip stays held while the state is read (input silent for 100 ms releases the clutch)
        holder = _Streamer(ws, seq + 1, x=0.002 * 19)
        holder.start()
        try:
            state = _wait(live, lambda s: s["snapshot"]["phase"] == "recovery" and s["snapshot"]["clutch"])
        finally:
            holder.stop()
        seq = holder.seq
        assert state["snapshot"]["clutch"] is True
        # silence while engaged: after 100 ms the robot holds and the clutch must be re-engaged
        # (the guard trips on one tick and the clutch is released on the next: wait for both)
        state = _wait(live, lambda s: s["teleop"]["stale_trips"] >= 1 and s["snapshot"]["clutch"] is False)
        assert state["snapshot"]["phase"] == "recovery"
        # release and re-engage (streaming at the headset's rate), then mark correcting over REST
        for _ in range(15):  # a real release lasts longer than a tick or two
            seq += 1
            ws.send_text(_controller(seq, grip=False))
            ws.receive_json()
            time.sleep(1 / 72)
        streamer = _Streamer(ws, seq + 1)
        streamer.start()
        try:
            _wait(live, lambda s: s["snapshot"]["clutch"])
            marked = c.post(f"/api/v1/stations/{sid}/mark", headers=_auth(live["op"]))
            assert marked.status_code == 200 and marked.json()["phase_after"] == "correction"
            # a correction of some frames (0.2 s at 60 Hz) before the intervention ends
            marked_at = _state(live)["snapshot"]["frame"]
            _wait(live, lambda s: s["snapshot"]["frame"] >= marked_at + 12)
        finally:
            streamer.stop()
        ended = c.post(f"/api/v1/stations/{sid}/end-intervention", headers=_auth(live["op"]))
        assert ended.status_code == 200 and ended.json()["phase_after"] == "ended"
    state = _wait(live, lambda s: s["last_episode"] is not None and s["last_episode"]["episode_id"] == episode_id)
    assert state["last_episode"]["charged"] == state["last_episode"]["length"] > 0
    with live["db"].session() as s:
        ep = s.get(Episode, episode_id)
        assert ep.status == EpisodeStatus.COMPLETE and ep.intervened
        kinds = [seg.kind.value for seg in s.query(Segment).filter_by(episode_id=episode_id, labeled_by=LabeledBy.OPERATOR)
                 .order_by(Segment.first_frame)]
        assert kinds == ["policy", "recovery", "correction"]


def test_operators_drive_only_their_own_station(live):
    c, sid = live["client"], live["station"]
    r = c.post(f"/api/v1/stations/{sid}/episodes", json={"round_id": live["round"]}, headers=_auth(live["other"]))
    assert r.status_code == 403 and "own station" in r.json()["message"]
    with c.websocket_connect(f"/ws/teleop/{sid}?token={live['other']}") as ws:
        frame = ws.receive_json()
        assert frame["type"] == "error" and frame["status"] == 403
    with c.websocket_connect(f"/ws/teleop/{sid}") as ws:
        assert ws.receive_json()["status"] == 401
    assert _state(live)["teleop"]["accepted"] == 0


def test_odd_frames_get_an_error_frame_and_the_socket_stays_open(live):
    c, sid = live["client"], live["station"]
    with c.websocket_connect(f"/ws/teleop/{sid}?token={live['op']}") as ws:
        for odd in (b"\x00\x01binary", "[" * 50_000, "{" + " " * 70_000 + "}"):  # bytes, too deep, too long
            if isinstance(odd, bytes):
                ws.send_bytes(odd)
            else:
                ws.send_text(odd)
            frame = ws.receive_json()
            assert frame["type"] == "error" and frame["message"], frame
        ws.send_text(_controller(1, grip=False))
        assert ws.receive_json()["type"] == "ack"  # still open, and a good message still works
    assert _state(live)["teleop"]["accepted"] == 1


def test_a_binary_frame_is_refused_even_when_it_holds_a_good_message(live):
    c, sid = live["client"], live["station"]
    with c.websocket_connect(f"/ws/teleop/{sid}", subprotocols=["rac.v1", f"rac.token.{live['op']}"]) as ws:
        ws.send_bytes(_controller(1, grip=True).encode())
        frame = ws.receive_json()
        assert frame["type"] == "error" and frame["limit"] == "binary" and frame["clutch"] == "released", frame
        ws.send_text(_controller(1, grip=False))  # the refused one used no seq: 1 is still free
        assert ws.receive_json()["type"] == "ack"
    assert _state(live)["teleop"]["accepted"] == 1


def test_a_token_revoked_mid_session_closes_the_teleop_socket(live, monkeypatch):
    from server.api.routes import station_control

    monkeypatch.setattr(station_control, "TELEOP_RECHECK_S", 0.0)  # re-read at every message
    c, sid = live["client"], live["station"]
    with c.websocket_connect(f"/ws/teleop/{sid}?token={live['op']}") as ws:
        ws.send_text(_controller(1, grip=False))
        assert ws.receive_json()["type"] == "ack"
        with live["db"].session() as s:
            user = users.find_active_token(s, hash_token(live["op"])).user
            for token in users.list_tokens(s, user.id).items:
                users.revoke_token(s, token.id)
        ws.send_text(_controller(2, grip=True))
        frame = ws.receive_json()
        assert frame["type"] == "error" and frame["status"] == 401, frame
    assert _state_as_admin(live)["teleop"]["accepted"] == 1  # the message after the revocation changed nothing


def test_a_second_teleop_socket_takes_over_and_the_first_is_told(live):
    c, sid = live["client"], live["station"]
    with c.websocket_connect(f"/ws/teleop/{sid}?token={live['op']}") as old:
        old.send_text(_controller(1, grip=False))
        assert old.receive_json()["type"] == "ack"
        with c.websocket_connect(f"/ws/teleop/{sid}?token={live['op']}") as new:
            new.send_text(_controller(1, grip=False))  # its own sequence from 1
            assert new.receive_json()["type"] == "ack"
            old.send_text(_controller(2, grip=True))
            frame = old.receive_json()
            assert frame["type"] == "error" and frame["status"] == 409, frame
            new.send_text(_controller(2, grip=False))
            assert new.receive_json()["type"] == "ack"
    assert _state(live)["teleop"]["accepted"] == 3


def _state_as_admin(live):
    r = live["client"].get(f"/api/v1/stations/{live['station']}/state", headers=_auth(ADMIN_TOKEN))
    assert r.status_code == 200, r.text
    return r.json()


def test_state_stream_reports_phase_and_budget(live):
    c, sid = live["client"], live["station"]
    c.post(f"/api/v1/stations/{sid}/episodes", json={"round_id": live["round"], "mode": "intervention"},
           headers=_auth(ADMIN_TOKEN))
    with c.websocket_connect(f"/ws/station/{sid}?token={live['op']}") as ws:
        frames = [ws.receive_json() for _ in range(3)]
    assert all(f["type"] == "state" for f in frames)
    assert frames[-1]["snapshot"]["phase"] in ("policy", "ended")
    assert frames[-1]["budget"]["budget"] == 100_000
    aborted = c.post(f"/api/v1/stations/{sid}/abort", headers=_auth(live["op"]))
    assert aborted.status_code in (200, 409)


def _start(live) -> int:
    r = live["client"].post(f"/api/v1/stations/{live['station']}/episodes",
                            json={"round_id": live["round"], "mode": "intervention"}, headers=_auth(live["op"]))
    assert r.status_code == 201, r.text
    return r.json()["episode_id"]


def _filed(live, episode_id: int) -> None:
    """Abort the episode (unless it ended already) and wait until the station has filed it."""
    service = live["service"]
    aborted = live["client"].post(f"/api/v1/stations/{live['station']}/abort", headers=_auth(live["op"]))
    assert aborted.status_code in (200, 409), aborted.text  # 409: it had ended by itself
    wait_until(lambda: service.last_finished is not None and service.last_finished.episode_id == episode_id, 30,
               f"episode {episode_id} filed")


def test_the_state_reuses_a_budget_read_within_its_age_but_never_across_its_own_episodes(live):
    """The state stream's frames may carry a budget read up to a second ago (``budget_max_age_s``):
    a change made elsewhere shows within that age, this station's own episode starts and filings
    at once; ``GET /state`` (age 0) always reads it."""
    service = live["service"]
    first = _start(live)
    assert service.state(budget_max_age_s=3600).budget["recording_episodes"] == 1
    reads = service.budget_reads
    with live["db"].session() as s:  # another station (or process) starts recording into the round
        budget.start_episode(s, live["round"], mode=EpisodeMode.INTERVENTION)
    assert service.state(budget_max_age_s=3600).budget["recording_episodes"] == 1  # within the age: the read before
    assert service.budget_reads == reads
    assert service.state().budget["recording_episodes"] == 2  # age 0: read now
    assert _state(live)["budget"]["recording_episodes"] == 2  # and so does GET /state
    assert service.budget_reads == reads + 2
    # this station files its episode, then starts another: each time the next read is fresh, however young
    _filed(live, first)
    assert service.state(budget_max_age_s=3600).budget["recording_episodes"] == 1
    second = _start(live)
    assert service.state(budget_max_age_s=3600).budget["recording_episodes"] == 2
    assert service.budget_reads == reads + 4
    _filed(live, second)


def test_the_cameras_show_the_scene_before_the_first_episode(tmp_path, sqlite_url):
    app = create_app(make_settings(tmp_path, sqlite_url))
    db = app.state.db
    with db.session() as s:
        station_id = stations.create_station(s, name="sim-idle").id
    backend = SimBackend(SimConfig(cameras=("overhead", "left_wrist"), image_size=(64, 64)))
    service = StationService(station_id, db, app.state.frames, backend)
    service.start()
    try:
        assert not service.loop.snapshot().running
        latest = service.latest
        assert latest.observation is not None and latest.frame is None and latest.seq > 0
        for cam in ("overhead", "left_wrist"):
            image = latest.observation.images[cam]
            assert image.shape == (64, 64, 3)
            assert image.std() > 5.0  # the table and the arms, not a black frame
    finally:
        service.stop()
        db.dispose()


def test_the_api_state_leaves_out_what_only_the_3d_view_draws(tmp_path, sqlite_url):
    from rac_core.sim_view import SimRobotView
    from storage.framestore import FrameStore

    backend = SimBackend(SimConfig(cameras=()))
    db = Database(sqlite_url)
    try:
        service = StationService(1, db, FrameStore(tmp_path / "frames"), backend, view=SimRobotView(backend))
        snap = service.loop.snapshot()
        assert len(snap.tool_poses) == 2 and snap.joint_positions is not None  # for the console
        state = service.state().snapshot
        assert "tool_poses" not in state and "joint_positions" not in state
        json.dumps(state)  # what the API and the state stream send
    finally:
        db.dispose()


def test_a_live_station_refuses_a_dagger_round_and_names_the_command():
    from rac_core.errors import Conflict
    from rac_core.vocabulary import EpisodeMode, Protocol
    from server.station.service import arbitration_mode

    with pytest.raises(Conflict, match="rac collect"):
        arbitration_mode(Protocol.DAGGER, EpisodeMode.INTERVENTION)
    assert arbitration_mode(Protocol.DAGGER, EpisodeMode.DEMO).value == "demo"  # its round 0 is demos as usual
