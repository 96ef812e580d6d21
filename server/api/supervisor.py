"""What the supervisor page shows: the overview of every station, experiment and study.

``build_overview`` reads the database through the repositories (and ``server.training.curves`` for the
figures' data, shared with the viser dashboard) and the live stations through their snapshots and
loop windows; it never touches a backend. The page (``server/api/static/supervisor.html``) polls it
through ``GET /api/v1/supervisor/overview``.

The database part costs the same for every viewer and mostly stands still, so
:class:`OverviewCache` shares it between viewers for ``CACHE_S`` seconds and, after that, reads
again only the experiments whose aggregates say something changed. The stations part is
read fresh for every request (it is cheap and it is what moves).
"""

from __future__ import annotations

import datetime as dt
import threading
import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

from rac_core.errors import RacError
from rac_core.evaluation import Interval, mean_interval, milestone_rates, wilson_interval
from rac_core.vocabulary import EpisodeStatus, JobStatus, Protocol, Role, RoundStatus
from server.api.auth import Principal
from server.training.curves import (
    MAX_ROWS,
    _page,
    curve_axis,
    evaluation_milestones,
    learning_curve,
    loss_points,
    segment_composition,
)
from server.api.schemas.supervisor import (
    AxisPublic,
    CurvePointPublic,
    EvaluationRow,
    ExperimentCard,
    JobRow,
    LoopWindowPublic,
    MilestoneRate,
    Rate,
    RoundRow,
    StationCard,
    StudyArm,
    StudyProgress,
    TokenRow,
    UserRow,
)
from storage.repositories import checkpoints as checkpoints_repo
from storage.repositories import episodes as episodes_repo
from storage.repositories import evaluations as evaluations_repo
from storage.repositories import experiments as experiments_repo
from storage.repositories import jobs as jobs_repo
from storage.repositories.overview import change_marks
from storage.repositories import stations as stations_repo
from storage.repositories import users as users_repo

CACHE_S = 1.0  # the database part of the overview is re-read at most this often (s)
LOSS_POINTS = 200  # a job's loss history is thinned to at most this many points
LATE_P99_TICKS = 1.0  # a station whose lateness p99 exceeds this many tick periods is in trouble
STUDY_KEY, ARM_KEY = "study", "arm"  # experiment config keys ``rac study run`` writes (server.study)
ROUND0_ARM = "round-0"  # the arm name of a study's shared round-0 experiment


def rate(iv: Interval | None) -> Rate | None:
    """An interval as the API returns it."""
    return None if iv is None else Rate(estimate=iv.estimate, low=iv.low, high=iv.high)


# -- stations ----------------------------------------------------------------------------------------


def station_trouble(card: StationCard) -> list[str]:
    """Why a live station needs a supervisor's look now (empty: it is fine)."""
    out = []
    if card.last_error:
        out.append(f"error: {card.last_error}")
    w = card.window
    if w is not None:
        if w.dropped_ticks:
            out.append(f"{w.dropped_ticks} dropped ticks in the last minute")
        if w.stall_ticks:
            out.append(f"{w.stall_ticks} stalled ticks in the last minute (the policy's chunk was late)")
        tick_ms = 1000.0 / card.control_hz if card.control_hz else None
        if tick_ms and w.late_p99_ms is not None and w.late_p99_ms > LATE_P99_TICKS * tick_ms:
            out.append(f"lateness p99 {w.late_p99_ms:.1f} ms exceeds a tick ({tick_ms:.1f} ms)")
    return out


def station_cards(session: Any, manager: Any) -> list[StationCard]:
    """Every registered station (and any live one not registered), with its live state."""
    rows = {s.id: s for s in _page(stations_repo.list_stations, session)}
    operators = {u.id: u.name for u in _page(users_repo.list_users, session)}
    live = set(manager.ids()) if manager is not None else set()
    cards = []
    for sid in sorted(set(rows) | live):
        row = rows.get(sid)
        base = dict(id=sid, name=row.name if row else f"station {sid}", backend=row.backend if row else "?",
                    operator=operators.get(row.operator_id) if row and row.operator_id else None)
        service = _live(manager, sid) if sid in live else None
        cards.append(_live_card(base, service) if service is not None else StationCard(
            **base, live=False, control_hz=None, running=False, episode_id=None, mode=None, phase=None,
            clutch=False, elapsed_s=0.0, frame=0, interventions=0, checkpoint=None, round_id=None,
            last_outcome=None, last_error=None, window=None, trouble=[]))
    return cards


def _live(manager: Any, station_id: int) -> Any:
    try:
        return manager.get(station_id)
    except RacError:  # it stopped between ids() and get()
        return None


def _live_card(base: dict[str, Any], service: Any) -> StationCard:
    snap = service.loop.snapshot()
    window = getattr(service, "window", None)
    card = StationCard(
        **base, live=True, control_hz=float(service.loop.config.control_hz), running=snap.running,
        episode_id=snap.episode_id, mode=snap.mode, phase=snap.phase if snap.running else None,
        clutch=bool(snap.running and snap.clutch), elapsed_s=float(snap.elapsed_s), frame=int(snap.frame),
        interventions=int(snap.interventions), checkpoint=snap.policy, round_id=service.round_id,
        last_outcome=snap.last_outcome, last_error=snap.last_error,
        window=LoopWindowPublic(**asdict(window.reading())) if window is not None else None, trouble=[])
    card.trouble = station_trouble(card)
    return card


# -- experiments -------------------------------------------------------------------------------------


def episode_tally(episodes: list[Any]) -> dict[int, dict[str, int]]:
    """Round id -> episodes by outcome: success / failure (complete), aborted, incomplete,
    recording; ``excluded`` counts the excluded among them as well."""
    out: dict[int, dict[str, int]] = {}
    for ep in episodes:
        counts = out.setdefault(ep.round_id, {"success": 0, "failure": 0, "aborted": 0, "incomplete": 0,
                                              "recording": 0, "excluded": 0})
        if ep.status == EpisodeStatus.COMPLETE and ep.outcome is not None:
            counts[ep.outcome.value] += 1
        elif ep.status.value in counts:
            counts[ep.status.value] += 1
        counts["excluded"] += bool(ep.excluded)
    return out


def round_rows(session: Any, exp: Any) -> list[RoundRow]:
    """The experiment's rounds against their budgets."""
    tally = episode_tally(_page(episodes_repo.list_episodes, session, experiment_id=exp.id))
    composition = segment_composition(session, exp.id)
    empty = {"success": 0, "failure": 0, "aborted": 0, "incomplete": 0, "recording": 0, "excluded": 0}
    return [RoundRow(id=r.id, index=r.index, status=r.status.value, budget=r.budget, charged=r.charged,
                     overspend=max(0, r.charged - r.budget), episodes=tally.get(r.id, dict(empty)),
                     composition=composition.get(r.index, {}))
            for r in exp.rounds]


def thin(points: list[tuple[float, float]], limit: int = LOSS_POINTS) -> list[tuple[float, float]]:
    """At most ``limit`` of ``points`` (sorted), evenly spaced, the last one always kept."""
    points = sorted(points)
    if len(points) <= limit:
        return points
    step = len(points) / (limit - 1)
    return [points[int(i * step)] for i in range(limit - 1)] + [points[-1]]


def job_rows(session: Any, exp: Any) -> list[JobRow]:
    """The experiment's training jobs, newest last; a failed one carries its whole error."""
    index_of_round = {r.id: r.index for r in exp.rounds}
    out = []
    for job in _page(jobs_repo.list_jobs, session, experiment_id=exp.id):
        progress = job.progress or {}
        pts = loss_points(progress)
        step, loss = (pts[-1] if pts else (None, None))
        error = (job.error or "no error was recorded") if job.status == JobStatus.FAILED else None
        out.append(JobRow(id=job.id, round_index=index_of_round.get(job.round_id), status=job.status.value,
                          step=step, loss=loss, error=error, losses=thin(pts)))
    return out


def evaluation_rows(session: Any, exp: Any) -> list[EvaluationRow]:
    """The experiment's evaluations with their rates and 95% intervals, oldest first."""
    index_of_round = {r.id: r.index for r in exp.rounds}
    milestones = {m.evaluation_id: m for m in evaluation_milestones(session, exp.id)}
    subtasks = list(exp.task.subtasks or [])
    out = []
    for summary in _page(evaluations_repo.list_evaluations, session, experiment_id=exp.id):
        ev = evaluations_repo.get_evaluation(session, summary.id)
        trials = list(ev.trials)
        round_index = None
        if ev.checkpoint_id is not None:
            round_index = index_of_round.get(checkpoints_repo.get_checkpoint(session, ev.checkpoint_id).round_id)
        m = milestones.get(ev.id)
        success = progress = recoveries = None
        profile: list[MilestoneRate] = []
        if trials:
            success = rate(wilson_interval(sum(bool(t.success) for t in trials), len(trials)))
            progress = rate(mean_interval([float(t.progress) for t in trials]))
            recoveries = sum(int(t.recoveries) for t in trials) / len(trials)
            if subtasks:  # trial reached sub-task k when it completed k+1 of them: index progress-1
                furthest = [min(int(t.progress), len(subtasks)) - 1 for t in trials]
                profile = [MilestoneRate(name=n, estimate=iv.estimate, low=iv.low, high=iv.high)
                           for n, iv in milestone_rates(furthest, subtasks).items()]
        out.append(EvaluationRow(
            id=ev.id, round_index=round_index, checkpoint_id=ev.checkpoint_id, status=ev.status.value,
            trials=len(trials), success=success, progress=progress, recoveries_mean=recoveries,
            milestones=[MilestoneRate(name=n, estimate=iv.estimate, low=iv.low, high=iv.high)
                        for n, iv in (m.rates.items() if m else ())],
            profile=profile))
    return out


def experiment_card(session: Any, exp: Any) -> ExperimentCard:
    """One experiment with everything the page shows of it."""
    config = exp.config or {}
    curve = [CurvePointPublic(round_index=p.round_index, human_frames=p.human_frames, trials=p.trials,
                              success=Rate(estimate=p.success_rate, low=p.success_lo, high=p.success_hi),
                              progress=Rate(estimate=p.mean_progress, low=p.progress_lo, high=p.progress_hi))
             for p in learning_curve(session, exp.id)]
    return ExperimentCard(
        id=exp.id, name=exp.name, protocol=exp.protocol.value, status=exp.status.value, task=exp.task.name,
        subtasks=list(exp.task.subtasks or []), round_budget=exp.round_budget, num_rounds=exp.num_rounds,
        study=_str_or_none(config.get(STUDY_KEY)), arm=_str_or_none(config.get(ARM_KEY)),
        rounds=round_rows(session, exp), jobs=job_rows(session, exp), evaluations=evaluation_rows(session, exp),
        curve=curve)


def _str_or_none(value: Any) -> str | None:
    return None if value is None else str(value)


# -- studies, users ---------------------------------------------------------------------------------


def study_progress(cards: list[ExperimentCard]) -> list[StudyProgress]:
    """The studies among the experiments (``rac study run`` names each in its config)."""
    studies: dict[str, list[StudyArm]] = {}
    for card in cards:
        if card.study is None:
            continue
        if card.arm == ROUND0_ARM:
            total = 1
        else:
            total = 1 + (1 if card.protocol == Protocol.BATCHED_DEMOS.value else card.num_rounds)
        done = sum(r.status == RoundStatus.TRAINED.value for r in card.rounds)
        newest = card.curve[-1].success if card.curve else None
        studies.setdefault(card.study, []).append(StudyArm(
            arm=card.arm or card.name, experiment_id=card.id, rounds_done=min(done, total), rounds_total=total,
            newest_success=newest))
    return [StudyProgress(name=name, arms=arms, done=sum(a.rounds_done for a in arms),
                          total=sum(a.rounds_total for a in arms))
            for name, arms in sorted(studies.items())]


def admin_rows(session: Any) -> tuple[list[UserRow], list[TokenRow]]:
    """Every user and every token's metadata (no secret, no hash)."""
    users = _page(users_repo.list_users, session)
    tokens = []
    for user in users:
        for tok in _page(users_repo.list_tokens, session, user_id=user.id):
            tokens.append(TokenRow(id=tok.id, user=user.name, name=tok.name, created_at=tok.created_at,
                                   last_used_at=tok.last_used_at, revoked=tok.revoked_at is not None))
    return ([UserRow(id=u.id, name=u.name, role=u.role.value, is_active=u.is_active) for u in users],
            sorted(tokens, key=lambda t: t.id))


def experiment_cards(session: Any) -> list[ExperimentCard]:
    """Every experiment's card, oldest first (at most MAX_ROWS experiments)."""
    out = []
    for row in experiments_repo.list_experiments(session, offset=0, limit=MAX_ROWS).items:
        out.append(experiment_card(session, experiments_repo.get_experiment(session, row.id)))
    return out


class OverviewCache:
    """The database part of the overview, shared by every viewer.

    At most every ``ttl_s`` seconds it asks the database which experiments changed
    (``storage.repositories.overview.change_marks``: a few aggregates per experiment) and reads
    only those again; ``track_changes=False`` reads every experiment again every time.
    """

    def __init__(self, ttl_s: float = CACHE_S, *, track_changes: bool = True,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.ttl_s = ttl_s
        self.track_changes = track_changes
        self.clock = clock
        self._lock = threading.Lock()
        self._at = -1e9
        self._cards: dict[int, tuple[Any, ExperimentCard]] = {}  # experiment id -> (its marks, its card)
        self._value: tuple[list[ExperimentCard], list[StudyProgress]] | None = None
        self.reads = 0  # experiment cards read from the database (tests and the bench)

    def get(self, session_scope: Callable[[], Any]) -> tuple[list[ExperimentCard], list[StudyProgress]]:
        """The experiments and studies as they stand (at most ``ttl_s`` seconds old)."""
        with self._lock:  # one read at a time: a second request waits for it and shares it
            if self._value is not None and self.clock() - self._at < self.ttl_s:
                return self._value
            with session_scope() as session:
                self._value = self._read(session)
            self._at = self.clock()
            return self._value

    def _read(self, session: Any) -> tuple[list[ExperimentCard], list[StudyProgress]]:
        if not self.track_changes:
            cards = experiment_cards(session)
            self.reads += len(cards)
            return cards, study_progress(cards)
        marks = change_marks(session)
        fresh: dict[int, tuple[Any, ExperimentCard]] = {}
        for exp_id in sorted(marks)[:MAX_ROWS]:
            cached = self._cards.get(exp_id)
            if cached is None or cached[0] != marks[exp_id]:
                cached = (marks[exp_id], experiment_card(session, experiments_repo.get_experiment(session, exp_id)))
                self.reads += 1
            fresh[exp_id] = cached
        self._cards = fresh
        cards = [card for _, card in fresh.values()]
        return cards, study_progress(cards)


def curve_x_axis(cards: list[ExperimentCard]) -> AxisPublic:
    """The x-axis the page's learning-curve figures share: every experiment's points on it."""
    axis = curve_axis([p.human_frames for card in cards for p in card.curve])
    return AxisPublic(lo=axis.lo, hi=axis.hi, ticks=list(axis.ticks))


def viewer_sees_admin(principal: Principal) -> bool:
    """Whether the page shows users and tokens to ``principal`` (admins only)."""
    return principal.has_role(Role.ADMIN)


def now_utc() -> dt.datetime:
    """The overview's timestamp."""
    return dt.datetime.now(dt.UTC)
