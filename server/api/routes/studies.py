"""Studies (``rac study run``): everyone who reads experiments reads their reports.

The report of a study is written into the DB after every finished step and at its end
(``server.study``); these routes serve it as it is, for the supervisor page's Studies section.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Request

from server.api.deps import AnyUser, SessionDep
from server.api.errors import ERROR_RESPONSES
from server.api.schemas.common import NAME_CHECK
from server.api.schemas.studies import StudyArmRounds, StudyReportBody, StudySummary
from server.study.config import StudyConfig
from server.study.state import study_state
from storage.models import utcnow
from storage.repositories import studies as repo

router = APIRouter(prefix="/studies", tags=["studies"], responses=ERROR_RESPONSES)

# the check and pattern of every name (no control characters: a NUL would not even reach PostgreSQL),
# so that the OpenAPI document says what the route refuses
StudyName = Annotated[str, Path(min_length=1, max_length=128, description="The study's name (its config's name)"),
                      NAME_CHECK]


def study_summary(row: repo.StudyReport) -> StudySummary:
    """How far a study's report got, arm by arm (its config says how many rounds each will run); its
    state is filled in per request (it changes with the clock, not with the report)."""
    report = row.report
    config = StudyConfig.from_mapping(report["config"])
    arms = [StudyArmRounds(arm=arm, rounds_done=sum(r["arm"] == arm for r in report["rows"]),
                           rounds_total=config.last_round(arm) + 1) for arm in config.arms]
    return StudySummary(name=row.name, updated_at=row.updated_at, complete=row.complete, state="stopped",
                        heartbeat_at=None, arms=arms, rounds_done=sum(a.rounds_done for a in arms),
                        rounds_total=sum(a.rounds_total for a in arms))


def summary_cache(request: Request) -> dict[str, tuple[Any, StudySummary]]:
    """The app's study summaries by name, each with the (updated_at, complete) it was read at."""
    cache = getattr(request.app.state, "study_summaries", None)
    if cache is None:
        cache = request.app.state.study_summaries = {}
    return cache


@router.get("", response_model=list[StudySummary])
def list_studies(request: Request, session: SessionDep, _: AnyUser) -> list[StudySummary]:
    """Every study with a report in the DB, by name: when it was written and the rounds done per arm."""
    # the supervisor page asks this with every poll: a report is read again only once it was rewritten
    cache, now = summary_cache(request), utcnow()
    out = []
    for name, mark in sorted(repo.report_marks(session).items()):
        written = (mark.updated_at, mark.complete)
        if name not in cache or cache[name][0] != written:
            cache[name] = (written, study_summary(repo.get_report(session, name)))
        out.append(cache[name][1].model_copy(update={
            "state": study_state(mark.complete, mark.heartbeat_at, now), "heartbeat_at": mark.heartbeat_at}))
    return out


@router.get("/{name}", response_model=StudyReportBody)
def get_study(name: StudyName, session: SessionDep, _: AnyUser) -> StudyReportBody:
    """A study's report as report.json holds it (404 for a study with no report)."""
    return StudyReportBody.model_validate(repo.get_report(session, name).report)
