"""Study reports: what ``rac study run`` found, as its report.json holds it, one row per study."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from rac_core.errors import InvalidInput, NotFound
from storage.models import StudyReport, utcnow
from storage.repositories.common import flush


class NoStudyReport(NotFound):
    """No report has been written for this study (yet)."""


def upsert_report(session: Session, name: str, report: dict[str, Any], *, complete: bool) -> StudyReport:
    """Store ``report`` as the study's report, replacing the one it had; ``complete``: every step done.

    InvalidInput for an empty name or a report that is not a JSON object.
    """
    if not isinstance(name, str) or not name.strip():
        raise InvalidInput("a study report needs the study's name", field="name")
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


def report_marks(session: Session) -> dict[str, tuple[dt.datetime, bool]]:
    """Study name -> (when its report was last written, complete), without reading the reports."""
    rows = session.execute(select(StudyReport.name, StudyReport.updated_at, StudyReport.complete))
    return {name: (at, bool(complete)) for name, at, complete in rows}
