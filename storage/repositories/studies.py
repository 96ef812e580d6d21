"""Study reports: what ``rac study run`` found, as its report.json holds it, one row per study."""

from __future__ import annotations

import datetime as dt
from typing import Any, NamedTuple

from sqlalchemy import select
from sqlalchemy.orm import Session

from rac_core.errors import InvalidInput, NotFound
from rac_core.text import check_name
from storage.models import StudyReport, utcnow
from storage.repositories.common import flush


class NoStudyReport(NotFound):
    """No report has been written for this study (yet)."""


def upsert_report(session: Session, name: str, report: dict[str, Any], *, complete: bool) -> StudyReport:
    """Store ``report`` as the study's report, replacing the one it had; ``complete``: every step done.

    InvalidInput for a name that is no name (rac_core.text) or a report that is not a JSON object.
    """
    if not isinstance(name, str):
        raise InvalidInput("a study report needs the study's name", field="name")
    check_name(name)
    if not isinstance(report, dict):
        raise InvalidInput("a study report is a JSON object", field="report")
    row = session.scalar(select(StudyReport).where(StudyReport.name == name))
    if row is None:
        row = StudyReport(name=name, report=report, complete=complete, updated_at=utcnow())
        session.add(row)
    else:
        row.report, row.complete, row.updated_at = report, complete, utcnow()
    flush(session, f"report of study {name!r}")
    return row


def get_report(session: Session, name: str) -> StudyReport:
    """The report of the study named ``name``, or NoStudyReport."""
    row = session.scalar(select(StudyReport).where(StudyReport.name == name))
    if row is None:
        raise NoStudyReport(f"study {name!r} has no report", study=name)
    return row


def list_reports(session: Session) -> list[StudyReport]:
    """Every study's report, by name."""
    return list(session.scalars(select(StudyReport).order_by(StudyReport.name)))


def beat(session: Session, name: str, at: dt.datetime | None = None) -> bool:
    """Mark the study named ``name`` alive (its runner calls this every few seconds); the report and
    its ``updated_at`` stay as they are. False when the study has no report yet."""
    row = session.scalar(select(StudyReport).where(StudyReport.name == name))
    if row is None:
        return False
    row.heartbeat_at = at or utcnow()
    flush(session, f"heartbeat of study {name!r}")
    return True


class StudyMark(NamedTuple):
    """What a study's report row says without its report: when it was written, complete, last beat."""

    updated_at: dt.datetime
    complete: bool
    heartbeat_at: dt.datetime | None


def report_marks(session: Session) -> dict[str, StudyMark]:
    """Study name -> its StudyMark, without reading the reports."""
    rows = session.execute(select(StudyReport.name, StudyReport.updated_at, StudyReport.complete,
                                  StudyReport.heartbeat_at))
    return {name: StudyMark(at, bool(complete), beat_at) for name, at, complete, beat_at in rows}
