"""``GET /metrics``: who may scrape, and the counters moving while a live sim episode runs."""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from rac_core.scripted_policies import WeakExpertPolicy
from rac_core.sim.env import SimBackend, SimConfig
from rac_core.vocabulary import EpisodeMode, Outcome, Protocol, Role
from server.api.app import create_app
from server.api.auth import hash_token, new_token
from server.settings import Settings
from server.station.service import StationService
from storage.db import Database
from storage.models import Episode
from storage.repositories import budget, experiments, job_queue, stations, tasks, users
from tests.server.conftest import ADMIN_TOKEN
from tests.waiting import wait_for

METRICS_TOKEN = "test-metrics-scrape-token"


def _settings(tmp_path, url: str) -> Settings:
    return Settings(data_dir=tmp_path, database_url=url, admin_token=ADMIN_TOKEN, metrics_token=METRICS_TOKEN)


def _user_token(db: Database, name: str, role: Role) -> str:
    token = new_token()
    with db.session() as s:
        user = users.create_user(s, name=name, role=role)
        users.create_token(s, user.id, token_hash=hash_token(token))
    return token


def _auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]


def _scrape(client: TestClient, token: str = METRICS_TOKEN) -> Samples:
    r = client.get("/metrics", headers=_auth(token))
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/plain")
    out: Samples = {}
    for family in text_string_to_metric_families(r.text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def _value(samples: Samples, name: str, **labels: str) -> float:
    """Sum of the samples named ``name`` whose labels include ``labels``."""
    want = set(labels.items())
    return sum(v for (n, ls), v in samples.items() if n == name and want <= set(ls))


def _station_metrics(samples: Samples) -> dict[str, float]:
    return {n: v for (n, _), v in samples.items() if n.startswith(("rac_station_", "rac_teleop_messages"))
            or n == "rac_control_ticks_total"}


def _wait_for(client: TestClient, what: str, predicate: Callable[[Samples], bool], timeout: float = 60.0) -> Samples:
    return wait_for(lambda: _scrape(client), predicate, timeout, f"/metrics never showed {what}", 0.05,
                    show=_station_metrics)


def test_scraping_needs_the_metrics_token_or_a_user_token(tmp_path, sqlite_url):
    app = create_app(_settings(tmp_path, sqlite_url))
    operator = _user_token(app.state.db, "ana", Role.OPERATOR)
    with TestClient(app) as client:
        assert client.get("/metrics").status_code == 401
        assert client.get("/metrics", headers=_auth("rac_not-a-real-token-at-all")).status_code == 401
        samples = _scrape(client, METRICS_TOKEN)
        assert _value(samples, "rac_database_up") == 1.0
        assert _value(samples, "rac_training_jobs", state="queued") == 0.0
        _scrape(client, operator)  # any role may read the service's state
        # the earlier requests are timed by route template
        samples = _scrape(client, operator)
        assert _value(samples, "rac_http_request_duration_seconds_count", route="/metrics", status="2xx") >= 2
        assert _value(samples, "rac_http_request_duration_seconds_count", route="/metrics", status="4xx") >= 2


def test_budgets_jobs_and_worker_heartbeats_come_from_the_database(tmp_path, sqlite_url, monkeypatch):
    from server.api import metrics

    monkeypatch.setattr(metrics, "DB_CACHE_S", 0.0)  # every scrape reads the database afresh
    app = create_app(_settings(tmp_path, sqlite_url))
    db = app.state.db
    with db.session() as s:
        task = tasks.create_task(s, name="t", subtasks=["insert", "seat", "place"])
        exp_id = experiments.create_experiment(s, name="e", task_id=task.id, protocol=Protocol.RAC,
                                               round_budget=500, num_rounds=2).id
        budget.close_round(s, budget.open_round(s, exp_id).id)
        round_id = budget.open_round(s, exp_id).id
        for length, human in ((120, 40), (80, 0)):
            ep = budget.start_episode(s, round_id, mode=EpisodeMode.INTERVENTION, seed=1)
            budget.finish_episode(s, ep.id, outcome=Outcome.FAILURE, progress=1, length=length,
                                  human_frames=human, intervened=human > 0)
        job_queue.enqueue(s, exp_id, round_id=None)
        job_queue.enqueue(s, exp_id, round_id=None)
    with TestClient(app) as client:
        before = _scrape(client)
        assert _value(before, "rac_round_budget_frames", experiment=str(exp_id), round="1") == 500
        # Algorithm 1: the intervened episode charges its full length, the policy-only failure nothing
        assert _value(before, "rac_round_charged_frames", experiment=str(exp_id), round="1") == 120
        assert _value(before, "rac_episodes", experiment=str(exp_id), mode="intervention", outcome="failure") == 2
        assert _value(before, "rac_training_jobs", state="queued") >= 2  # closing round 0 queued one too
        with db.session() as s:
            job = job_queue.claim_next(s, "worker-a")
            job_queue.heartbeat(s, job.id, "worker-a", {"step": 40, "samples_per_s": 812.5})
        after = _scrape(client)
        assert _value(after, "rac_training_jobs", state="running") == 1
        assert _value(after, "rac_training_samples_per_second", worker="worker-a") == 812.5
        assert _value(after, "rac_training_step", job=str(job.id)) == 40
        assert abs(_value(after, "rac_worker_heartbeat_timestamp_seconds", worker="worker-a") - time.time()) < 60


def _controller(seq: int, *, grip: bool) -> str:
    pose = {"position": [0.0, 0.0, 0.0], "quaternion": [0.0, 0.0, 0.0, 1.0]}
    buttons = {"grip": grip, "trigger": 0.0, "a_x": False, "b_y": False}
    return json.dumps({"seq": seq, "t_client": seq / 72.0, "right": {"pose": pose, "buttons": buttons}})


class _Streamer(threading.Thread):
    """Holds the grip: controller messages at 72 Hz until stopped."""

    def __init__(self, ws) -> None:
        super().__init__(daemon=True)
        self.ws, self.seq, self._halt = ws, 1, threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            self.ws.send_text(_controller(self.seq, grip=True))
            self.ws.receive_json()
            self.seq += 1
            time.sleep(1 / 72)

    def stop(self) -> None:
        self._halt.set()
        self.join(5)


@pytest.mark.slow
def test_counters_move_while_a_live_episode_runs(tmp_path, sqlite_url):
    app = create_app(_settings(tmp_path, sqlite_url))
    db = app.state.db
    op_token = _user_token(db, "ana", Role.OPERATOR)
    with db.session() as s:
        op_id = users.find_active_token(s, hash_token(op_token)).user.id
        station = stations.create_station(s, name="sim-metrics")
        stations.assign_operator(s, station.id, op_id)
        task = tasks.create_task(s, name="bimanual-assembly", subtasks=["insert", "seat", "place"])
        exp = experiments.create_experiment(s, name="metrics", task_id=task.id, protocol=Protocol.RAC,
                                            round_budget=100_000, num_rounds=2)
        budget.close_round(s, budget.open_round(s, exp.id).id)
        round_id, station_id, exp_id = budget.open_round(s, exp.id).id, station.id, exp.id
    backend = SimBackend(SimConfig())
    service = StationService(station_id, db, app.state.frames, backend,
                             policy_for=lambda _exp: WeakExpertPolicy(backend, failure_rate=0.0), max_episode_s=30)
    # a loaded test machine can hold the streaming thread up past the headset's 100 ms stale-input
    # timeout, which drops the clutch until the grip is released; that rule has its own tests
    service.human.guard.timeout_s = 2.0
    app.state.stations.add(service)
    sid = str(station_id)
    with TestClient(app) as client:
        before = _scrape(client)
        assert _value(before, "rac_station_episode_running", station=sid) == 0.0
        r = client.post(f"/api/v1/stations/{station_id}/episodes", headers=_auth(op_token),
                        json={"round_id": round_id, "mode": "intervention", "seed": 3})
        assert r.status_code == 201, r.text

        # the policy drives: ticks and inferences are counted, the lateness histogram fills
        ticks0 = _value(before, "rac_control_ticks_total", station=sid)
        live = _wait_for(client, "ticks and an inference", lambda m: (
            _value(m, "rac_control_ticks_total", station=sid) > ticks0 + 30
            and _value(m, "rac_inference_latency_seconds_count", station=sid) >= 1))
        assert _value(live, "rac_station_episode_running", station=sid) == 1.0
        assert _value(live, "rac_station_phase", station=sid, phase="policy") == 1.0
        assert _value(live, "rac_control_lateness_seconds_count", station=sid) >= 30
        later = _wait_for(client, "the tick counter moving on", lambda m: (
            _value(m, "rac_control_ticks_total", station=sid) > _value(live, "rac_control_ticks_total", station=sid)))
        assert (_value(later, "rac_control_lateness_seconds_count", station=sid)
                > _value(live, "rac_control_lateness_seconds_count", station=sid))

        # the operator takes over: teleop messages are counted and their latency to the action tallied
        with client.websocket_connect(f"/ws/teleop/{station_id}?token={op_token}") as ws:
            streamer = _Streamer(ws)
            streamer.start()
            try:
                taken = _wait_for(client, "human actions from teleop samples", lambda m: (
                    _value(m, "rac_teleop_message_to_action_seconds_count", station=sid) >= 10))
            finally:
                streamer.stop()
        assert _value(taken, "rac_station_episode_interventions", station=sid) >= 1
        assert _value(taken, "rac_teleop_messages_accepted_total", station=sid) >= 3
        # a sample is at most a tick or two old when an action is made from it
        assert _value(taken, "rac_teleop_message_to_action_seconds_bucket", station=sid, le="0.1") >= 10

        # the operator aborts: the episode is filed with its committed frames, by mode and outcome
        aborted = client.post(f"/api/v1/stations/{station_id}/abort", headers=_auth(op_token))
        assert aborted.status_code in (200, 409), aborted.text  # 409: it ended on its own just before
        filed = _wait_for(client, "the episode filed", lambda m: (
            _value(m, "rac_station_episodes_total", station=sid, mode="rac") == 1
            and _value(m, "rac_episodes", experiment=str(exp_id), mode="intervention", status="recording") == 0
            and _value(m, "rac_episodes", experiment=str(exp_id), mode="intervention") == 1))
        frames = _value(filed, "rac_frames_recorded_total", station=sid)
        with db.session() as s:
            length = s.get(Episode, r.json()["episode_id"]).length
        assert frames == length > 0
        assert _value(filed, "rac_station_episode_running", station=sid) == 0.0
        assert _value(filed, "rac_http_request_duration_seconds_count",
                      route="/api/v1/stations/{station_id}/episodes", method="POST") == 1
    service.stop()


def _exposed_names(app) -> set[str]:
    suffixes = {"counter": ("_total",), "histogram": ("_bucket", "_count", "_sum"), "gauge": ("",)}
    return {f.name + s for f in app.state.metrics.registry.collect() for s in suffixes[f.type]}


def test_the_grafana_dashboard_asks_only_for_metrics_the_service_exposes(tmp_path, sqlite_url):
    dashboard = json.loads((Path(__file__).parents[3] / "deploy" / "grafana" / "rac-station.json").read_text())
    exprs = [t["expr"] for p in dashboard["panels"] for t in p.get("targets", [])]
    exprs += [v["query"]["query"] for v in dashboard["templating"]["list"] if v["type"] == "query"]
    wanted = {name for e in exprs for name in re.findall(r"\brac_[a-z_]+", e)}
    assert len(wanted) >= 15
    from webui.metrics import ConsoleCollector  # what rac serve registers beside the console

    app = create_app(_settings(tmp_path, sqlite_url))
    app.state.metrics.registry.register(ConsoleCollector(SimpleNamespace(views=lambda: [])))
    exposed = _exposed_names(app)
    assert not wanted - exposed, f"the dashboard queries metrics /metrics does not have: {sorted(wanted - exposed)}"
