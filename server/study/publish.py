"""A study's report: built from the DB, written as report.json, report.md and the figures, and
kept in the DB for the supervisor page (``write_report`` at the end, ``write_progress`` after
every finished step); ``run_study`` runs what is left, then writes it."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from server.study.config import StudyConfig
from server.study.figures import draw_figures, figure_data
from server.study.report import build_rows, findings, render_markdown
from server.study.runner import Event, Study, StudyPaths, write_atomically
from storage.db import Database
from storage.repositories import studies

REPORT_MD = "report.md"
REPORT_JSON = "report.json"


def _report(study: Study, db: Database, *, so_far: bool, out: Path | None) -> dict[str, Any]:
    """The report from the DB; the figures are drawn into ``out`` (None: not drawn, ``file`` None)."""
    rows = build_rows(db, study.config, study.steps(so_far=so_far))
    found = findings(study.config, rows)
    data = figure_data(study.config, rows)
    files = draw_figures(data, out) if out is not None else dict.fromkeys(data)
    return {"study": study.config.name, "config": study.config.as_dict(),
            "experiments": study.experiments(so_far=so_far), "rows": rows, "findings": found,
            "figures": {name: {"file": files[name], "data": data[name]} for name in files}}


def _store(db: Database, report: dict[str, Any], *, complete: bool) -> None:
    with db.session() as s:
        studies.upsert_report(s, report["study"], report, complete=complete)


def write_report(study: Study) -> dict[str, Any]:
    """The report of a finished study from the DB: report.json, the figures, report.md, and the
    same report in the DB (complete), where the supervisor page reads it."""
    db, _ = study.paths.open()
    try:
        report = _report(study, db, so_far=False, out=study.out)
        _store(db, report, complete=True)
    finally:
        db.dispose()
    files = {name: fig["file"] for name, fig in report["figures"].items()}
    write_atomically(study.out / REPORT_JSON, json.dumps(report, indent=1))
    write_atomically(study.out / REPORT_MD, render_markdown(study.config, report["rows"], report["findings"], files))
    return report


def write_progress(study: Study) -> dict[str, Any]:
    """The report of the steps committed so far, into the DB only (no files, no figures drawn: the
    page draws them from their data); the runner calls it after every finished step."""
    db, _ = study.paths.open()
    try:
        report = _report(study, db, so_far=True, out=None)
        _store(db, report, complete=False)
    finally:
        db.dispose()
    return report


def run_study(paths: StudyPaths, config: StudyConfig, out: Path, *, resume: bool = False, jobs: int | None = None,
              progress: Callable[[Event], None] | None = None) -> dict[str, Any]:
    """Run every step of the study not done yet, then write its report; returns report.json's content.

    The report so far is in the DB from the start (before round 0 ends it has no rows) and after
    every step, and the study beats there while it runs, so the supervisor page tells a running
    study from a stopped one."""
    db, _ = paths.open()
    try:
        def beat(study: Study) -> None:
            with db.session() as s:
                studies.beat(s, study.config.name)

        study = Study(paths, config, out, resume=resume, jobs=jobs, progress=progress, on_step=write_progress,
                      on_beat=beat)
        write_progress(study)
        study.run()
    finally:
        db.dispose()
    return write_report(study)
