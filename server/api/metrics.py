"""``GET /metrics``: the service's health in the Prometheus text format, for Prometheus and Grafana.

What a scrape reports, and where each number comes from:

- per live station (label ``station``, the station id): control ticks and the late, dropped and
  stalled ones (``LoopStats``), the loop's lateness histogram, the policy's inference latency
  histogram, the teleop message-to-action latency histogram (``rac_core.tally`` tallies that
  the loop thread, the chunk runner and the teleop input fill), teleop messages accepted and
  refused, episodes filed by mode and outcome, frames committed to the frame store, and the live
  phase / clutch / running gauges from the loop's snapshot;
- from the database, shared by every station and worker of a deployment: episodes per
  experiment, mode, status and outcome; each round's budget and charged frames; training jobs
  per state; each running job's worker heartbeat time, step and training samples/s;
- per HTTP route template (label ``route``, never the raw path): request latency histogram.

The control loop never waits for a scrape: it only increments plain counters and tallies
(``rac_core.tally``), which :class:`RacCollector` copies on the scraping thread. The database
part is cached for :data:`DB_CACHE_S`, so a fast scraper costs the database a few GROUP BYs a
second at most. Nothing here is a global: each app has its own registry.

Scraping needs a bearer token: the dedicated ``RAC_METRICS_TOKEN`` when it is set (what a
Prometheus server should use; it can do nothing else), or any active user's token (operator or
above: every role may read the service's state).
"""

from __future__ import annotations

import hmac
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Request, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from prometheus_client.utils import floatToGoString

from rac_core.tally import TallyReading
from server.api.auth import hash_token, principal_for_token, unauthorized
from server.settings import Settings
from storage.db import Database
from storage.repositories import metrics as metrics_repo

DB_CACHE_S = 2.0  # how long the database aggregates of one scrape are reused (s)
# Upper bounds of the HTTP request latency buckets (s)
HTTP_BOUNDS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
UNMATCHED_ROUTE = "unmatched"  # the route label of requests no route matched (keeps the label set small)


def _histogram(name: str, doc: str, labels: list[str], rows: Iterable[tuple[list[str], TallyReading]],
               scale: float = 1.0) -> HistogramMetricFamily:
    """A histogram family from tally readings; ``scale`` converts the tally's unit (ms -> s: 1e-3)."""
    family = HistogramMetricFamily(name, doc, labels=labels)
    for values, reading in rows:
        buckets = [(floatToGoString(round(bound * scale, 9)), n) for bound, n in reading.cumulative()]
        family.add_metric(values, buckets, reading.total * scale)
    return family


@dataclass
class _FiledEpisodes:
    """What the collector has read so far from one station's list of filed episodes."""

    seen: int = 0  # entries of recorder.finished already counted
    episodes: dict[tuple[str, str], int] = field(default_factory=dict)  # (mode, outcome) -> count
    committed_frames: int = 0  # frames of the filed episodes
    reported_frames: int = 0  # the largest frames-recorded value reported (a counter never goes down)


class RacCollector(Collector):
    """Reads the live stations' counters and the database's aggregates at each scrape."""

    def __init__(self, stations: Any, db: Database, clock: Callable[[], float] = time.monotonic) -> None:
        self.stations = stations  # server.station.service.StationManager
        self.db = db
        self._clock = clock
        self._lock = threading.Lock()  # concurrent scrapes; never taken by the control loop
        self._filed: dict[int, _FiledEpisodes] = {}
        self._db_cache: tuple[float, list[Metric]] | None = None

    def collect(self) -> Iterator[Metric]:
        with self._lock:
            yield from self._station_metrics()
            yield from self._database_metrics()

    # -- live stations -----------------------------------------------------------------------
    def _station_metrics(self) -> list[Metric]:
        ticks = CounterMetricFamily("rac_control_ticks", "Control ticks run", labels=["station"])
        late = CounterMetricFamily(
            "rac_control_late_ticks", "Control ticks that started more than 2 ms after their nominal time",
            labels=["station"])
        dropped = CounterMetricFamily(
            "rac_control_dropped_ticks", "Nominal tick slots skipped because the loop fell behind", labels=["station"])
        stalled = CounterMetricFamily(
            "rac_control_stalled_ticks", "Policy ticks held because the next action chunk was late", labels=["station"])
        running = GaugeMetricFamily("rac_station_episode_running", "1 while an episode runs", labels=["station"])
        clutch = GaugeMetricFamily("rac_station_clutch_engaged", "1 while the human drives", labels=["station"])
        frame = GaugeMetricFamily("rac_station_episode_frames", "Frames of the current (or last) episode",
                                  labels=["station"])
        interventions = GaugeMetricFamily("rac_station_episode_interventions",
                                          "Interventions in the current (or last) episode", labels=["station"])
        phase = GaugeMetricFamily("rac_station_phase", "Arbitration phase of the station (1 for the current one)",
                                  labels=["station", "phase"])
        accepted = CounterMetricFamily("rac_teleop_messages_accepted", "Headset teleop messages accepted",
                                       labels=["station"])
        rejected = CounterMetricFamily("rac_teleop_messages_rejected",
                                       "Headset teleop messages refused (malformed or out of order)", labels=["station"])
        stale = CounterMetricFamily("rac_teleop_stale_trips", "Times stale teleop input made the arms hold",
                                    labels=["station"])
        episodes = CounterMetricFamily("rac_station_episodes", "Episodes the station filed, by mode and outcome",
                                       labels=["station", "mode", "outcome"])
        frames = CounterMetricFamily("rac_frames_recorded", "Frames committed to the frame store", labels=["station"])
        lateness, inference, teleop = [], [], []
        for station_id in self.stations.ids():
            try:
                service = self.stations.get(station_id)
            except Exception:  # stopped between ids() and get()
                continue
            sid = [str(station_id)]
            loop = service.loop
            stats = loop.stats
            ticks.add_metric(sid, stats.ticks)
            late.add_metric(sid, stats.late_ticks)
            dropped.add_metric(sid, stats.dropped_ticks)
            stalled.add_metric(sid, stats.stall_ticks)
            lateness.append((sid, stats.lateness.read()))
            runner = loop.runner
            if runner is not None:
                inference.append((sid, runner.inference_latency.read()))
            teleop.append((sid, service.human.message_to_action.read()))
            snap = loop.snapshot()
            running.add_metric(sid, float(snap.running))
            clutch.add_metric(sid, float(snap.clutch))
            frame.add_metric(sid, snap.frame)
            interventions.add_metric(sid, snap.interventions)
            if snap.phase is not None:
                phase.add_metric([*sid, snap.phase], 1.0)
            accepted.add_metric(sid, service.teleop.accepted)
            rejected.add_metric(sid, service.teleop.rejected)
            stale.add_metric(sid, service.human.guard.trips)
            filed = self._read_filed(station_id, service.recorder)
            for (mode, outcome), n in sorted(filed.episodes.items()):
                episodes.add_metric([*sid, mode, outcome], n)
            frames.add_metric(sid, filed.reported_frames)
        return [
            ticks, late, dropped, stalled,
            _histogram("rac_control_lateness_seconds", "How late each control tick started against its nominal time",
                       ["station"], lateness, scale=1e-3),
            _histogram("rac_inference_latency_seconds", "Wall time of each policy inference (one action chunk)",
                       ["station"], inference),
            _histogram("rac_teleop_message_to_action_seconds",
                       "Age of the teleop sample each human action was computed from (receipt to action)",
                       ["station"], teleop),
            running, clutch, frame, interventions, phase, accepted, rejected, stale, episodes, frames,
        ]

    def _read_filed(self, station_id: int, recorder: Any) -> _FiledEpisodes:
        filed = self._filed.setdefault(station_id, _FiledEpisodes())
        finished = recorder.finished  # appended by the recorder's finisher thread only
        for item in finished[filed.seen:len(finished)]:
            summary = item.summary
            outcome = "aborted" if summary.aborted else summary.outcome.value
            key = (summary.spec.mode.value, outcome)
            filed.episodes[key] = filed.episodes.get(key, 0) + 1
            filed.committed_frames += item.committed_frames
            filed.seen += 1
        # an episode's frames move from the open writer to the filed list a moment after it ends:
        # a scrape in between would see them in neither, so the counter keeps its largest value
        now = filed.committed_frames + recorder.recording_committed_frames
        filed.reported_frames = max(filed.reported_frames, now)
        return filed

    # -- database ----------------------------------------------------------------------------
    def _database_metrics(self) -> list[Metric]:
        now = self._clock()
        if self._db_cache is not None and now - self._db_cache[0] < DB_CACHE_S:
            return self._db_cache[1]
        up = GaugeMetricFamily("rac_database_up", "1 when the last scrape could read the database")
        try:
            with self.db.session() as session:
                counts = metrics_repo.episode_counts(session)
                rounds = metrics_repo.round_budgets(session)
                states = metrics_repo.job_states(session)
                jobs = metrics_repo.running_jobs(session)
        except Exception:  # a database outage is what this gauge reports, not a failed scrape
            up.add_metric([], 0.0)
            out: list[Metric] = [up]
        else:
            up.add_metric([], 1.0)
            out = [up, *self._episode_families(counts), *self._round_families(rounds), *self._job_families(states, jobs)]
        self._db_cache = (now, out)
        return out

    @staticmethod
    def _episode_families(counts: list[metrics_repo.EpisodeCount]) -> list[Metric]:
        family = GaugeMetricFamily("rac_episodes", "Episodes in the database by experiment, mode, status and outcome",
                                   labels=["experiment", "mode", "status", "outcome"])
        for c in counts:
            family.add_metric([str(c.experiment_id), c.mode, c.status, c.outcome], c.count)
        return [family]

    @staticmethod
    def _round_families(rounds: list[metrics_repo.RoundBudget]) -> list[Metric]:
        labels = ["experiment", "round", "status"]
        budget = GaugeMetricFamily("rac_round_budget_frames", "A round's frame budget B", labels=labels)
        charged = GaugeMetricFamily("rac_round_charged_frames", "Frames charged to a round's budget so far",
                                    labels=labels)
        for r in rounds:
            values = [str(r.experiment_id), str(r.round_index), r.status]
            budget.add_metric(values, r.budget)
            charged.add_metric(values, r.charged)
        return [budget, charged]

    @staticmethod
    def _job_families(states: dict[str, int], jobs: list[metrics_repo.RunningJob]) -> list[Metric]:
        by_state = GaugeMetricFamily("rac_training_jobs", "Training jobs by state", labels=["state"])
        for state, n in sorted(states.items()):
            by_state.add_metric([state], n)
        labels = ["job", "experiment", "worker"]
        heartbeat = GaugeMetricFamily("rac_worker_heartbeat_timestamp_seconds",
                                      "Unix time of the last heartbeat of a running job's worker", labels=labels)
        rate = GaugeMetricFamily("rac_training_samples_per_second", "Training throughput a worker last reported",
                                 labels=labels)
        step = GaugeMetricFamily("rac_training_step", "Optimizer step a worker last reported", labels=labels)
        for job in jobs:
            values = [str(job.job_id), str(job.experiment_id), job.worker]
            if job.heartbeat_at is not None:
                heartbeat.add_metric(values, job.heartbeat_at.timestamp())
            if isinstance(job.progress.get("samples_per_s"), (int, float)):
                rate.add_metric(values, float(job.progress["samples_per_s"]))
            if isinstance(job.progress.get("step"), (int, float)):
                step.add_metric(values, float(job.progress["step"]))
        return [by_state, heartbeat, rate, step]


def route_template(scope: dict[str, Any]) -> str:
    """The template of the route a request matched (``/api/v1/episodes/{episode_id}``).

    ``scope["route"]`` is the matched route; in an included router its ``path`` may lack the
    router's prefix, so the prefix is recovered as the part of the raw path in front of what the
    route's own pattern matches (prefixes are literal). A request no route took is
    :data:`UNMATCHED_ROUTE`, so raw paths never become label values.
    """
    route = scope.get("route")
    template = getattr(route, "path", None)
    if not template:
        return UNMATCHED_ROUTE
    pattern = getattr(route, "path_regex", None)
    path = scope.get("path", "")
    if pattern is not None:
        for i in range(len(path)):
            if (i == 0 or path[i] == "/") and pattern.fullmatch(path[i:]):
                return path[:i] + template
    return template


class HttpMetricsMiddleware:
    """ASGI middleware timing every HTTP request by method, route template and status class."""

    def __init__(self, app: Any, histogram: Histogram) -> None:
        self.app = app
        self.histogram = histogram

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = {"code": 500}

        async def send_timed(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                status["code"] = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_timed)
        finally:
            template = route_template(scope)
            self.histogram.labels(scope.get("method", ""), template, f"{status['code'] // 100}xx").observe(
                time.perf_counter() - started)


@dataclass
class Metrics:
    """The app's metrics: its registry, the station/database collector and the HTTP histogram."""

    registry: CollectorRegistry
    collector: RacCollector
    http: Histogram


_bearer = HTTPBearer(auto_error=False, description="RAC_METRICS_TOKEN, or any user's API token")


def scraper(request: Request,
            credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> str:
    """Who scrapes: ``metrics`` (the RAC_METRICS_TOKEN) or a user's name; 401 otherwise."""
    if credentials is None or not credentials.credentials:
        raise unauthorized("missing bearer token: send 'Authorization: Bearer <token>' (RAC_METRICS_TOKEN)")
    token = credentials.credentials
    settings: Settings = request.app.state.settings
    if settings.metrics_token and hmac.compare_digest(hash_token(token), hash_token(settings.metrics_token)):
        return "metrics"
    principal = principal_for_token(token, settings.admin_token, request.app.state.db.session)
    if principal is None:
        raise unauthorized("unknown, revoked or deactivated token")
    return principal.name  # every role (operator and above) may read the service's state


router = APIRouter(tags=["metrics"])


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Prometheus text exposition format"},
               401: {"description": "No token, or an unknown one"}},
)
def metrics(request: Request, _who: Annotated[str, Depends(scraper)]) -> Response:
    """Station health, episodes, budgets, training jobs and HTTP latency in the Prometheus text format."""
    registry: CollectorRegistry = request.app.state.metrics.registry
    return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)


def install_metrics(app: FastAPI) -> Metrics:
    """Give ``app`` its metrics registry, mount ``GET /metrics`` and time every HTTP request."""
    registry = CollectorRegistry(auto_describe=False)
    collector = RacCollector(app.state.stations, app.state.db)
    registry.register(collector)
    http = Histogram("rac_http_request_duration_seconds", "HTTP request latency by route template",
                     ["method", "route", "status"], buckets=HTTP_BOUNDS_S, registry=registry)
    app.state.metrics = Metrics(registry, collector, http)
    app.include_router(router)
    app.add_middleware(HttpMetricsMiddleware, histogram=http)
    return app.state.metrics
